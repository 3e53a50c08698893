"""Whole-inference speed at batch 1: compile time, FPS, forward FLOPs and achieved GFLOP/s.

    python benchmarks/inference.py [--configs synthetic vmrd vmrd_hires] [--repeats 3]

"Whole inference" = what ``inference.Predictor.__call__`` does: resize + pad an image of the
dataset's size, the jitted ``predict`` (backbone, RPN, proposals, object head, class-wise NMS,
grasp head, relation head), and the NumPy post-processing back to original pixels. Random
weights (speed does not depend on them; every stage runs at its static size). FLOPs are XLA's
cost analysis of the compiled ``predict``. One config per subprocess. Prints a table and writes
benchmarks/results/inference.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from common import REPO, load_config, merge_rows, peak_rss_gib, print_table, time_it, write_json  # noqa: E402

IMAGE_SIZE = {"synthetic": (320, 320), "vmrd": (756, 1008), "vmrd_hires": (756, 1008)}


def measure(name: str, repeats: int) -> dict:
    import jax
    import numpy as np

    from mtgrasp_jax.inference import Predictor
    from mtgrasp_jax.model.network import build_model
    from mtgrasp_jax.training.step import init_state

    cfg = load_config(name)
    cfg.data.classes = "synthetic" if name == "synthetic" else "vmrd"
    model = build_model(cfg)
    state, _ = init_state(cfg, model)
    predictor = Predictor(cfg, state.variables, model)
    image = np.random.default_rng(0).integers(0, 255, IMAGE_SIZE[name] + (3,), dtype=np.uint8)
    canvas, size, _ = predictor.prepare(image)
    t = time.perf_counter()
    compiled = predictor.predict_fn.lower(predictor.variables, canvas[None], size[None]).compile()
    compile_s = time.perf_counter() - t
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    flops = float(cost.get("flops", float("nan")))
    jax.block_until_ready(compiled(predictor.variables, canvas[None], size[None]))
    whole = time_it(lambda: predictor(image), repeats=repeats, warmup=1)
    net = time_it(lambda: jax.block_until_ready(
        compiled(predictor.variables, canvas[None], size[None])), repeats=repeats, warmup=0)
    return {"config": name, "backbone": str(cfg.model.backbone.depth),
            "canvas": "x".join(map(str, cfg.data.canvas)),
            "image": "x".join(map(str, IMAGE_SIZE[name])),
            "proposals": cfg.model.rpn.post_nms_test, "compile_s": compile_s,
            "fps": 1.0 / whole["median_s"], "latency_s": whole["median_s"],
            "network_s": net["median_s"], "gflop": flops / 1e9,
            "gflop_per_s": flops / 1e9 / net["median_s"], "peak_rss_gib": peak_rss_gib()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", nargs="+", default=["synthetic", "vmrd", "vmrd_hires"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--child", default=None)
    a = ap.parse_args()
    if a.child:
        print("RESULT" + json.dumps(measure(a.child, a.repeats)))
        return
    rows = []
    for name in a.configs:
        proc = subprocess.run([sys.executable, __file__, "--child", name, "--repeats",
                               str(a.repeats)], capture_output=True, text=True, cwd=REPO)
        lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT")]
        if proc.returncode or not lines:
            print(proc.stderr[-3000:], file=sys.stderr)
            raise SystemExit(f"benchmark of {name} failed")
        rows.append(json.loads(lines[0][len("RESULT"):]))
        print_table(rows[-1:], list(rows[-1]))
    print_table(rows, ["config", "backbone", "canvas", "compile_s", "latency_s", "fps",
                       "gflop", "gflop_per_s", "peak_rss_gib"])
    write_json("inference", {"rows": merge_rows("inference", rows)})


if __name__ == "__main__":
    main()
