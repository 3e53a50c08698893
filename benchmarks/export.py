"""Export cost and the loaded artifact's latency versus the in-process jitted function.

    python benchmarks/export.py [--configs synthetic] [--workdir DIR] [--repeats 5]

For each config: a workdir holding a (random-weight) checkpoint is written (or ``--workdir``,
a trained one, is used), exported with ``mtgrasp_jax.export``, and the per-image latency of
``runtime.exported.ExportedModel`` (deserialized, in this process) and of
``inference.Predictor`` (in-process jit) are timed on the same image after warm-up.
Prints a table and writes benchmarks/results/export.json.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import load_config, print_table, time_it, write_json  # noqa: E402

IMAGE_SIZE = {"synthetic": (320, 320), "vmrd": (756, 1008), "vmrd_hires": (756, 1008)}


def make_workdir(name: str, root: Path) -> Path:
    from mtgrasp_jax.model.network import build_model
    from mtgrasp_jax.train_state.checkpoint import Checkpointer, save_config
    from mtgrasp_jax.training.step import init_state

    cfg = load_config(name)
    cfg.data.classes = "synthetic" if name == "synthetic" else "vmrd"
    workdir = root / name
    save_config(cfg, workdir)
    state, _ = init_state(cfg, build_model(cfg))
    ckpt = Checkpointer(workdir)
    ckpt.save(0, state, {})
    ckpt.close()
    return workdir


def measure(name: str, workdir: Path, out: Path, repeats: int) -> dict:
    import numpy as np

    from mtgrasp_jax.export import export_workdir
    from mtgrasp_jax.inference import Predictor
    from mtgrasp_jax.runtime.exported import ExportedModel

    t = time.perf_counter()
    meta = export_workdir(workdir, out)
    export_s = time.perf_counter() - t
    sizes = {f.name: f.stat().st_size / 2**20 for f in out.iterdir()}
    t = time.perf_counter()
    loaded = ExportedModel.load(out)
    load_s = time.perf_counter() - t
    predictor = Predictor.from_workdir(workdir)
    image = np.random.default_rng(0).integers(0, 255, IMAGE_SIZE[name] + (3,), dtype=np.uint8)
    t = time.perf_counter()
    loaded(image)
    first_call_s = time.perf_counter() - t
    exported_t = time_it(lambda: loaded(image), repeats=repeats, warmup=1)
    inproc_t = time_it(lambda: predictor(image), repeats=repeats, warmup=1)
    return {"config": name, "export_s": export_s, "artifact_mib": sizes["predict.jaxexport"],
            "weights_mib": sizes["weights.npz"], "load_s": load_s,
            "first_call_s": first_call_s, "exported_ms": 1e3 * exported_t["median_s"],
            "in_process_ms": 1e3 * inproc_t["median_s"], "platforms": meta["platforms"]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", nargs="+", default=["synthetic"])
    ap.add_argument("--workdir", default=None, help="a trained workdir (one config)")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in a.configs:
            workdir = Path(a.workdir) if a.workdir else make_workdir(name, tmp)
            rows.append(measure(name, workdir, tmp / f"{name}_exported", a.repeats))
    print_table(rows, ["config", "export_s", "artifact_mib", "weights_mib", "load_s",
                       "first_call_s", "exported_ms", "in_process_ms"])
    write_json("export", {"rows": rows})


if __name__ == "__main__":
    main()
