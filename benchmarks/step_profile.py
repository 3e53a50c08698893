"""Where the train step's time goes: an XLA profile of the compiled step, by part of the model.

    python benchmarks/step_profile.py [--config synthetic] [--online] [--steps 5] [--set a.b=v ...]

Compiles the train step on random-content batches of the config's exact shapes (as
``benchmarks/train_step.py``; ``--online``: the online-relation phase's step), traces ``--steps``
steps with ``jax.profiler`` and adds up the time of every XLA op by the model path in its HLO
metadata (e.g. ``OP2L.__call__/...``), forward and backward apart. Ops without
metadata (mostly the weight-gradient convolutions) are "(no op name)". Prints the parts, the op
kinds and the costliest single ops, and writes
``benchmarks/results/step_profile_<config>[_online].json``.

Independent ops may run at the same time on different cores, and a while loop's time includes
that of its body's ops (listed as well, under ``.../while/body``), so the op times add up to more
than the step's time; the wall time it prints is measured under the profiler, which slows the
step (use ``benchmarks/train_step.py`` for step times). Written for XLA:CPU, where the trace's
op events carry the HLO instruction names; this is the tool that found the sorts behind
``lax.top_k`` (see ``mtgrasp_jax/ops/selection.py``).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import sys
import tempfile
import time

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from common import load_config, write_json  # noqa: E402
from train_step import _override, _random_batch  # noqa: E402

_WRAPPERS = re.compile(r"^(?:(?:transpose|jvp|vmap|checkpoint|remat)\()+|\)+$")


def module_path(op_name: str, depth: int) -> tuple[str, str]:
    """An HLO ``op_name`` -> ("fwd" | "bwd", its first ``depth`` path parts without the jit and
    transformation wrappers)."""
    if not op_name:
        return "fwd", "(no op name)"
    parts = [_WRAPPERS.sub("", p) for p in op_name.split("/") if not p.startswith("jit(")]
    parts = [p for p in parts if p]
    return ("bwd" if "transpose(" in op_name else "fwd"), "/".join(parts[:depth]) or "(top)"


def hlo_op_names(hlo_text: str) -> dict[str, str]:
    """Instruction name -> op_name metadata ("" where it has none), from compiled HLO text."""
    names = {}
    for line in hlo_text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = ", line)
        if m:
            o = re.search(r'op_name="([^"]*)"', line)
            names[m.group(1)] = o.group(1) if o else ""
    return names


def profile(cfg, steps: int, online: bool, depth: int) -> dict:
    import jax
    import numpy as np

    from mtgrasp_jax.model.network import build_model
    from mtgrasp_jax.training.step import (
        init_state,
        make_mesh,
        make_train_step,
        shard_batch,
    )

    model = build_model(cfg)
    state, tx = init_state(cfg, model)
    mesh = make_mesh()
    step = make_train_step(cfg, model, tx, mesh, online_relations=online)
    batch = shard_batch(_random_batch(cfg, np.random.default_rng(0)), mesh)
    compiled = step.lower(state, batch).compile()
    names = hlo_op_names(compiled.as_text())
    for _ in range(3):
        state, m = compiled(state, batch)
    jax.block_until_ready(m)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            for _ in range(steps):
                state, m = compiled(state, batch)
            jax.block_until_ready(m)
        wall = (time.perf_counter() - t) / steps
        files = glob.glob(f"{tmp}/**/*.trace.json.gz", recursive=True)
        if not files:
            raise SystemExit(f"jax.profiler wrote no perfetto trace under {tmp}")
        events = json.load(gzip.open(files[0]))
    events = events["traceEvents"] if isinstance(events, dict) else events
    by_part, by_kind, by_op = collections.Counter(), collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") != "X" or e.get("name") not in names:
            continue
        ms = e.get("dur", 0) / 1000 / steps
        direction, path = module_path(names[e["name"]], depth)
        by_part[f"{direction} {path}"] += ms
        by_kind[re.sub(r"[.\d]+$", "", e["name"])] += ms
        by_op[e["name"]] += ms
    top_ops = [{"op": k, "ms": v, "op_name": names[k]} for k, v in by_op.most_common(15)]
    return {"wall_ms_per_step": wall * 1000, "ops_ms_per_step": sum(by_op.values()),
            "parts": dict(by_part.most_common()), "kinds": dict(by_kind.most_common(15)),
            "top_ops": top_ops}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="synthetic")
    ap.add_argument("--online", action="store_true", help="the online-relation phase's step")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--depth", type=int, default=3, help="model path parts to group by")
    ap.add_argument("--set", nargs="*", default=[], help="config overrides a.b=value")
    a = ap.parse_args()
    cfg = load_config(a.config)
    if a.config != "synthetic":
        cfg.data.classes = "vmrd"  # as benchmarks/train_step.py: no dataset is read
    _override(cfg, a.set)
    res = profile(cfg, a.steps, a.online, a.depth)
    print(f"{a.config}{' (online phase)' if a.online else ''}: "
          f"{res['wall_ms_per_step']:.0f} ms per step (wall), "
          f"{res['ops_ms_per_step']:.0f} ms of op time")
    print("\n| ms/step | part of the model |\n|---|---|")
    for k, v in list(res["parts"].items())[:25]:
        print(f"| {v:.1f} | {k} |")
    print("\n| ms/step | op kind |\n|---|---|")
    for k, v in res["kinds"].items():
        print(f"| {v:.1f} | {k} |")
    print("\n| ms/step | op | op_name |\n|---|---|---|")
    for r in res["top_ops"]:
        print(f"| {r['ms']:.1f} | {r['op']} | {r['op_name'][-90:]} |")
    name = f"step_profile_{a.config}" + ("_online" if a.online else "")
    write_json(name, {"config": a.config, "online": a.online, "overrides": list(a.set), **res})


if __name__ == "__main__":
    main()
