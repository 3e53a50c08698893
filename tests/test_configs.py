"""``configs/`` as a package (``configs.get_config``) and the one config-file loader
(``mtgrasp_jax/config_file.py``) reading its files by path from anywhere."""

import importlib.util
import sys
from pathlib import Path

import pytest

import configs
from mtgrasp_jax.config_file import ConfigFileError, load_config_file

REPO = Path(__file__).resolve().parents[1]


def test_the_package_names_every_config_file():
    files = sorted(p.stem for p in (REPO / "configs").glob("*.py") if p.stem != "__init__")
    assert sorted(configs.NAMES) == files


def test_get_config_by_name():
    c = configs.get_config("sim")
    assert c.data.classes == "sim" and c.model.backbone.depth == "tiny"   # synthetic's network
    assert configs.get_config("vmrd").to_dict() == load_config_file(
        str(REPO / "configs" / "vmrd.py")).to_dict()
    with pytest.raises(ValueError, match=r"no config 'vmdr' in configs/ \(one of synthetic, "):
        configs.get_config("vmdr")


def test_a_config_of_the_package_loads_by_path_without_the_checkout_on_sys_path(monkeypatch):
    """configs/sim.py imports configs.synthetic: the loader puts the folder above the package
    on sys.path while the file runs, and takes it off again."""
    def is_repo(entry):
        return Path(entry or ".").resolve() == REPO

    monkeypatch.setattr(sys, "path", [p for p in sys.path if not is_repo(p)])
    for name in [m for m in sys.modules if m == "configs" or m.startswith("configs.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.chdir(REPO.parent)
    assert importlib.util.find_spec("configs") is None
    before = list(sys.path)
    c = load_config_file(str(REPO / "configs" / "sim.py"))
    assert c.data.classes == "sim" and c.data.canvas == (240, 320)
    assert sys.path == before


def test_a_file_outside_a_package_and_the_argument(tmp_path):
    (tmp_path / "one.py").write_text(
        "from ml_collections import ConfigDict\n\n\n"
        "def get_config(arg='a'):\n    return ConfigDict({'arg': arg})\n")
    assert load_config_file(str(tmp_path / "one.py")).arg == "a"
    assert load_config_file(str(tmp_path / "one.py"), "b").arg == "b"
    (tmp_path / "list.py").write_text("def get_config():\n    return [1]\n")
    with pytest.raises(ConfigFileError, match=r"list\.py: get_config\(\) returned list"):
        load_config_file(str(tmp_path / "list.py"))
    with pytest.raises(ConfigFileError, match=r"^--config x: no such file"):
        load_config_file(str(tmp_path / "none.py"), flag="--config x")
