"""Load a config file from configs/ by name (the configs folder is not a package)."""

import importlib.util
from pathlib import Path

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def load_config(name: str):
    spec = importlib.util.spec_from_file_location(f"_config_{name}", CONFIGS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config()
