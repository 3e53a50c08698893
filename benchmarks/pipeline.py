"""Data benchmarks: synthetic dataset generation time and input-pipeline throughput.

    python benchmarks/pipeline.py [--root cache/synthetic_default] [--batches 40]

1. Generates the default synthetic dataset (3000 + 300 images, 320 x 320) into ``--root`` (a
   temporary directory by default; an existing dataset with the same parameters is reused and
   then no generation time is reported) and reports seconds and images/s.
2. Pipeline throughput (batches/s and images/s, after warm-up) of ``make_train_dataset`` with
   all augmentations on, for
   * the synthetic setting: 320 x 320 images, canvas (320, 320), batch 4;
   * a VMRD-sized setting: synthetic images generated at 756 x 1008 (H x W, VMRD's size),
     short side 600, max size 1000, canvas (608, 800), batch 2;
   each with ``num_workers`` 0 (in process, 2 reader threads) and 2 (grain worker processes).

Prints a markdown table and writes ``benchmarks/results/pipeline.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mtgrasp_jax.atomic import write_text_atomic  # noqa: E402
from mtgrasp_jax.data import pipeline as P  # noqa: E402
from mtgrasp_jax.data.synthetic import ensure_dataset, read_manifest  # noqa: E402
from mtgrasp_jax.data.vmrd import VMRDReader  # noqa: E402
from mtgrasp_jax.labels import SYNTHETIC_CLASSES  # noqa: E402


def generation(root: Path | None, tmp: Path):
    root = root or tmp / "synthetic_default"
    reused = read_manifest(root) is not None  # a finished dataset is already there
    t0 = time.perf_counter()
    ensure_dataset(root)
    dt = time.perf_counter() - t0
    n = 3300
    if reused and dt < 5:
        print(f"generation: reused the dataset at {root} (no timing)", file=sys.stderr)
        return root, None
    return root, {"images": n, "seconds": round(dt, 2), "images_per_s": round(n / dt, 1),
                  "workers": os.cpu_count(), "image_size": [320, 320]}


def generation_cpu(n=40):
    """CPU seconds per 320 x 320 scene in this process (independent of other load)."""
    import numpy as np

    from mtgrasp_jax.data.synthetic import generate_scene

    t0 = time.process_time()
    for i in range(n):
        generate_scene(np.random.SeedSequence([0, 0, i]), (320, 320), 2, 5)
    return round(1000 * (time.process_time() - t0) / n, 1)


def throughput(records, cfg, batch_size, workers, batches, warmup=4):
    cfg = P.default_data_config() if cfg is None else cfg
    cfg.num_workers = workers
    it = iter(P.make_train_dataset(records, cfg, batch_size=batch_size, seed=0))
    for _ in range(warmup):
        next(it)
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    dt = time.perf_counter() - t0
    if hasattr(it, "close"):
        it.close()
    return {"batch_size": batch_size, "num_workers": workers, "batches": batches,
            "seconds": round(dt, 3), "batches_per_s": round(batches / dt, 2),
            "images_per_s": round(batches * batch_size / dt, 1)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=None,
                    help="where to generate the default synthetic dataset (default: a temp dir)")
    ap.add_argument("--batches", type=int, default=40, help="timed batches per setting")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "pipeline.json")
    a = ap.parse_args(argv)
    results = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                           "python": platform.python_version()},
               "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root, gen = generation(a.root, tmp)
        if gen is None and a.out.is_file():  # reused: keep the figure of the run that made it
            gen = json.loads(a.out.read_text()).get("generation_default")
        results["generation_default"] = gen
        results["generation_cpu_ms_per_image"] = generation_cpu()
        recs = VMRDReader(root, classes=SYNTHETIC_CLASSES).read_split("trainval")
        rows = []
        syn_cfg = P.default_data_config()
        for w in (0, 2):
            r = throughput(recs, syn_cfg.copy_and_resolve_references(), 4, w, a.batches)
            rows.append(("synthetic 320, canvas 320x320", r))
        big = ensure_dataset(tmp / "vmrd_sized", num_train=48, num_test=0,
                             image_size=(756, 1008), seed=1)
        big_recs = VMRDReader(big, classes=SYNTHETIC_CLASSES).read_split("trainval")
        vcfg = P.default_data_config()
        vcfg.short_side, vcfg.max_size, vcfg.canvas = 600, 1000, (608, 800)
        for w in (0, 2):
            r = throughput(big_recs, vcfg.copy_and_resolve_references(), 2, w,
                           max(a.batches // 2, 10))
            rows.append(("VMRD-sized 756x1008, 600 px, canvas 608x800", r))
    results["throughput"] = [{"setting": s, **r} for s, r in rows]
    print("\n| what | batch | workers | batches/s | images/s |")
    print("|---|---|---|---|---|")
    if gen:
        print(f"| generate default synthetic (3000+300 @ 320x320, {gen['workers']} procs) | - | "
              f"- | - | {gen['images_per_s']} ({gen['seconds']} s total) |")
    print(f"| generate one 320x320 scene, CPU time in one process | - | 1 | - | "
          f"{results['generation_cpu_ms_per_image']} ms/image |")
    for s, r in rows:
        print(f"| {s} | {r['batch_size']} | {r['num_workers']} | {r['batches_per_s']} | "
              f"{r['images_per_s']} |")
    write_text_atomic(a.out, json.dumps(results, indent=1) + "\n")
    print(f"\nwrote {a.out}")


if __name__ == "__main__":
    main()
