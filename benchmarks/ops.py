"""Time RoIAlign and NMS on the sizes the detector uses; `python benchmarks/ops.py`.

Prints a markdown table and writes ``benchmarks/results/ops.json``. Each entry: XLA compile time
of the jitted function, then (after one warm-up call) the median and minimum of ``--repeats``
calls, each ended with ``block_until_ready``. All implementations (``method=``) are timed so the
defaults in ``mtgrasp_jax/ops`` can be checked on other machines.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mtgrasp_jax.ops.nms import class_wise_nms, nms  # noqa: E402
from mtgrasp_jax.ops.roi_align import _CONTRACTIONS, roi_align, roi_align_per_image  # noqa: E402


def _time(fn, args, repeats):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))  # warm-up
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t0)
    mem = compiled.memory_analysis()
    temp_mb = None if mem is None else mem.temp_size_in_bytes / 1e6
    return {"compile_s": compile_s, "median_s": float(np.median(runs)),
            "min_s": float(np.min(runs)), "repeats": repeats, "temp_mb": temp_mb}, out


def _random_boxes(rng, n, extent, size):
    xy = rng.uniform(0, extent, (n, 2))
    wh = rng.uniform(size[0], size[1], (n, 2))
    return np.concatenate([xy, xy + wh], 1).astype(np.float32)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--only", choices=("roi_align", "nms"), default=None)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "ops.json"))
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    results = []

    def record(name, method, timed, kept=None):
        res, out = timed
        res = {"name": name, "method": method, **res}
        if kept is not None:
            res["kept"] = int(out[kept].sum())
        results.append(res)
        print(f"{name} [{method}]: median {res['median_s'] * 1e3:.1f} ms, "
              f"compile {res['compile_s']:.2f} s", flush=True)

    if args.only in (None, "roi_align"):
        # RoIAlign: 2 images x 256 RoIs on (2, 38, 50, 1024), 7x7, ratio 2, 1/16.
        b, h, w, c, per_image = 2, 38, 50, 1024, 256
        features = jnp.asarray(rng.standard_normal((b, h, w, c)), jnp.float32)
        boxes = jnp.asarray(_random_boxes(rng, b * per_image, 700.0, (16.0, 400.0)))
        batch_idx = jnp.asarray(np.repeat(np.arange(b), per_image), jnp.int32)
        cot = jnp.asarray(rng.standard_normal((b * per_image, 7, 7, c)), jnp.float32)
        per_image_fwd = lambda f, bx, bi: roi_align_per_image(
            f, bx.reshape(b, per_image, 4), 7, 1 / 16, 2)
        for method in ("roi_align_per_image", *_CONTRACTIONS):
            if method == "roi_align_per_image":
                fwd = per_image_fwd
            else:
                fwd = lambda f, bx, bi, method=method: roi_align(f, bx, bi, 7, 1 / 16, 2,
                                                                 method=method)
            record("roi_align fwd 2x256 RoIs, (2,38,50,1024) -> 7x7", method,
                   _time(fwd, (features, boxes, batch_idx), args.repeats))
            grad = jax.grad(lambda f, bx, bi, g, fwd=fwd: jnp.vdot(
                fwd(f, bx, bi).reshape(g.shape), g))
            record("roi_align fwd+bwd (grad wrt features)", method,
                   _time(grad, (features, boxes, batch_idx, cot), args.repeats))

    if args.only in (None, "nms"):
        # NMS: 6000 random boxes -> 300 (IoU 0.7), and ~300 -> 100.
        sizes = [(6000, 300, 800.0, (8.0, 200.0)), (300, 100, 600.0, (8.0, 200.0))]
        for n, k, extent, size in sizes:
            bx = jnp.asarray(_random_boxes(rng, n, extent, size))
            sc = jnp.asarray(rng.random(n), jnp.float32)
            valid = jnp.ones((n,), bool)
            for method in ("greedy", "matrix"):
                fn = lambda bx, sc, v, k=k, n=n, method=method: nms(bx, sc, 0.7, k, v, n, method)
                record(f"nms {n} -> {k} (IoU 0.7)", method,
                       _time(fn, (bx, sc, valid), args.repeats), kept=1)

        # Class-wise NMS: 300 RoIs x 32 classes -> 100 (IoU 0.3, score > 0.05).
        n, ncls = 300, 32
        base = _random_boxes(rng, n, 600.0, (8.0, 200.0))
        cbx = jnp.asarray(base[:, None, :] + rng.normal(0, 4.0, (n, ncls, 4)), jnp.float32)
        csc = jnp.asarray(rng.dirichlet(np.full(ncls, 0.3), n), jnp.float32)
        cvalid = jnp.ones((n,), bool)
        for method in ("greedy", "matrix"):
            fn = lambda bx, sc, v, method=method: class_wise_nms(bx, sc, 0.3, 100, 0.05, v,
                                                                 method=method)
            record(f"class_wise_nms {n} RoIs x {ncls} classes -> 100", method,
                   _time(fn, (cbx, csc, cvalid), max(2, args.repeats // 2) if method == "matrix"
                         else args.repeats), kept=3)

    env = {"jax": jax.__version__, "backend": jax.default_backend(),
           "devices": [str(d) for d in jax.devices()], "cpu_count": os.cpu_count(),
           "platform": platform.platform(), "xla_flags": os.environ.get("XLA_FLAGS", "")}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"env": env, "results": results}, indent=2) + "\n")

    print("\n| op | method | median ms | min ms | compile s | XLA temp MB |")
    print("|---|---|---|---|---|---|")
    for r in results:
        temp = "" if r["temp_mb"] is None else f"{r['temp_mb']:.0f}"
        name = r["name"] + (f" (kept {r['kept']})" if "kept" in r else "")
        print(f"| {name} | {r['method']} | {r['median_s'] * 1e3:.1f} | {r['min_s'] * 1e3:.1f} "
              f"| {r['compile_s']:.2f} | {temp} |")
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
