"""Small helpers shared by the benchmark scripts: timing, tables, JSON output, configs."""

from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from mtgrasp_jax.atomic import write_text_atomic  # noqa: E402


def load_config(name: str):
    """``configs/<name>.py``'s config (the checkout's ``configs`` package)."""
    from configs import get_config

    return get_config(name)


def time_it(fn, repeats: int = 5, warmup: int = 1) -> dict:
    """Median / min wall time of ``fn()`` (which must block until its result is ready)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return {"median_s": statistics.median(times), "min_s": min(times), "repeats": repeats}


def peak_rss_gib() -> float:
    """Peak resident memory of this process so far (GiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def machine() -> dict:
    import jax

    return {"platform": platform.platform(), "cpu_count": os.cpu_count(),
            "device": str(jax.devices()[0]), "jax": jax.__version__}


def print_table(rows: list[dict], columns: list[str]) -> None:
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for r in rows:
        cells = []
        for c in columns:
            v = r.get(c, "")
            cells.append(f"{v:.4g}" if isinstance(v, float) else str(v))
        print("| " + " | ".join(cells) + " |")


def merge_rows(name: str, rows: list[dict], key=("config", "overrides")) -> list[dict]:
    """``rows`` plus the rows of the existing ``results/<name>.json`` that were not measured
    again (same ``key`` fields), so ``--configs synthetic`` keeps the other configs' rows. Each
    row carries the date it was measured (``measured``)."""
    import time

    stamp = time.strftime("%Y-%m-%d")
    rows = [dict(r, measured=r.get("measured", stamp)) for r in rows]
    path = RESULTS / f"{name}.json"
    if not path.exists():
        return rows
    ident = [tuple(str(r.get(k)) for k in key) for r in rows]
    old = json.loads(path.read_text()).get("rows", [])
    kept = [r for r in old if tuple(str(r.get(k)) for k in key) not in ident]
    return rows + kept


def write_json(name: str, payload: dict) -> Path:
    """``payload`` with the machine's description, atomically to ``results/<name>.json``."""
    path = RESULTS / f"{name}.json"
    write_text_atomic(path, json.dumps({"machine": machine(), **payload}, indent=2))
    print(f"wrote {path}")
    return path
