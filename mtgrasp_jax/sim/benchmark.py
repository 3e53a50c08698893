"""The closed-loop grasping benchmark: the paper's Table III, in simulation (docs/sim.md).

    python -m mtgrasp_jax.sim.benchmark --ckpt DIR [--episodes 32] [--seed S]

For each scene type (cluttered, familiar stacking, complex stacking) it generates ``--episodes``
seeded scenes (``sim.scenes``; scene ``i`` of a type is the same for every row and every run
with the same seed), each with a random target object, and runs one episode per scene
(``sim.episode``) for each row:

* ``model``: the exported model (``--ckpt`` a training workdir, exported once into
  ``DIR/exported_sim`` by ``python -m mtgrasp_jax.export``, or an exported folder itself),
  loaded through ``runtime.exported`` as a robot process would, with the runtime's tree and plan;
* ``no-reasoning``: the same detections without relations: the target is grasped directly;
* ``ground-truth``: the simulator's boxes, classes, relations and grasps (the executor's upper
  bound).

Without ``--ckpt`` only the ground-truth row runs. It prints the table beside the paper's numbers
(cluttered 90.6 / familiar 71.9 / complex 59.4 % of 32 trials for the paper's network, 43.8 /
28.1 / 6.3 % for its cascaded baseline), the failures by cause and the mean time per step; it
writes the JSON (``--out``, default ``<ckpt>/sim_benchmark.json`` or
``runs/sim_benchmark.json``) and a picture strip of one episode (``--strip``, default beside the
JSON): at each step the RGB image with the detections, the chosen grasp and the tree.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mtgrasp_jax.atomic import write_json_atomic
from mtgrasp_jax.sim.gl import SimUnavailable

PAPER = {"cluttered": 90.6, "familiar": 71.9, "complex": 59.4}
PAPER_CASCADED = {"cluttered": 43.8, "familiar": 28.1, "complex": 6.3}
TITLES = {"cluttered": "cluttered scenes", "familiar": "familiar stacking (2-5)",
          "complex": "complex stacking (6-9)"}
ROWS = ("model", "no-reasoning", "ground-truth")


def load_exported(ckpt) -> tuple[object, str]:
    """(ExportedModel, its folder) for a training workdir (exported into ``DIR/exported_sim``,
    again when a checkpoint is newer than the export) or an exported folder."""
    from mtgrasp_jax.runtime.exported import ExportedModel

    ckpt = Path(ckpt)
    if not ckpt.is_dir():
        raise ValueError(f"--ckpt {ckpt}: no such folder")
    folder = ckpt if (ckpt / "metadata.json").is_file() else ckpt / "exported_sim"
    meta = folder / "metadata.json"
    newest = max((f.stat().st_mtime for f in (ckpt / "checkpoints").rglob("*") if f.is_file()),
                 default=0.0) if folder != ckpt and (ckpt / "checkpoints").is_dir() else 0.0
    if not meta.is_file() or meta.stat().st_mtime < newest:   # none yet, or older than the run
        r = subprocess.run([sys.executable, "-m", "mtgrasp_jax.export", "--ckpt", str(ckpt),
                            "--out", str(folder)], capture_output=True, text=True)
        if r.returncode != 0:
            line = (r.stderr.strip().splitlines() or ["export failed"])[-1]
            line = line.removeprefix("error: ")
            raise ValueError(line if str(ckpt) in line else f"--ckpt {ckpt}: {line}")
    return ExportedModel.load(folder), str(folder)


class Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, total: int, enabled: bool = True, width: int = 30):
        self.total, self.done, self.enabled, self.width = total, 0, enabled, width
        self.t0 = time.time()

    def update(self, text: str) -> None:
        self.done += 1
        if not self.enabled:
            return
        f = self.done / max(self.total, 1)
        bar = "#" * int(round(f * self.width))
        el = time.time() - self.t0
        eta = el / self.done * (self.total - self.done)
        sys.stderr.write(f"\r[{bar:<{self.width}}] {self.done}/{self.total} {text:<34} "
                         f"{el:5.0f}s, eta {eta:4.0f}s")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def _pct(s: int, n: int) -> str:
    return f"{s}/{n} ({100.0 * s / n:.1f}%)" if n else "-"


def summarise(results: dict, kinds) -> list[dict]:
    """One table row per scene type: per benchmark row its successes, episodes, rate and
    failure causes, and the paper's numbers."""
    from mtgrasp_jax.sim.episode import CAUSES

    table = []
    for kind in kinds:
        row = {"scene_type": kind, "paper": PAPER[kind], "paper_cascaded": PAPER_CASCADED[kind]}
        for name, eps in results.items():
            mine = [e for e in eps if e.kind == kind]
            s = sum(e.success for e in mine)
            row[name] = {"successes": s, "episodes": len(mine),
                         "rate": round(100.0 * s / len(mine), 1) if mine else None,
                         "causes": {c: sum(e.cause == c for e in mine) for c in CAUSES}}
        table.append(row)
    return table


def format_table(table, rows) -> str:
    head = ["scene type"] + [f"sim: {r}" for r in rows] + ["paper: ours", "paper: cascaded"]
    lines = []
    body = []
    for t in table:
        body.append([TITLES[t["scene_type"]]]
                    + [_pct(t[r]["successes"], t[r]["episodes"]) for r in rows]
                    + [f"{t['paper']:.1f}%", f"{t['paper_cascaded']:.1f}%"])
    widths = [max(len(x[k]) for x in [head] + body) for k in range(len(head))]
    fmt = lambda cells: " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True))
    lines.append(fmt(head))
    lines.append("-+-".join("-" * w for w in widths))
    lines += [fmt(b) for b in body]
    return "\n".join(lines)


def format_causes(table, rows) -> str:
    from mtgrasp_jax.sim.episode import CAUSES

    lines = ["failures by cause (all scene types):"]
    for r in rows:
        tot = {c: sum(t[r]["causes"][c] for t in table) for c in CAUSES}
        lines.append(f"  {r}: " + ", ".join(f"{c} {v}" for c, v in tot.items()))
    return "\n".join(lines)


def step_timings(episodes) -> dict:
    keys = ("render", "inference", "runtime", "physics")
    steps = [s for e in episodes for s in e.steps if s.times]
    if not steps:
        return {}
    out = {k: round(float(np.mean([s.times.get(k, 0.0) for s in steps])), 4) for k in keys}
    out["steps"] = len(steps)
    return out


def episode_strip(result, class_names) -> np.ndarray:
    """(H, W, 3) RGB: one panel per step (detections, the chosen grasp, the tree), side by
    side, with a caption."""
    import cv2

    from mtgrasp_jax import viz
    from mtgrasp_jax.labels import combine_directions
    from mtgrasp_jax.runtime.grasp_selection import select_detection_grasps

    panels = []
    for k, (rgb, det, grasp) in enumerate(result.frames):
        n = len(det)
        rel = (np.argmax(combine_directions(det.relation_probs), -1) if n
               else np.zeros((0, 0), np.int64))
        _, chosen = select_detection_grasps(det) if n else (None, np.zeros((0, 5)))
        img = viz.draw_scene(rgb, det.boxes, det.classes, class_names,
                             grasps=chosen if n else None,
                             grasp_owner=np.arange(n) if n else None, relations=rel,
                             scores=det.scores)
        if grasp is not None:
            viz.draw_grasp(img, grasp.grasp, (255, 255, 255), thickness=2)
        step = result.steps[k]
        what = (f"took {step.held_class}" if step.held_class else
                ("no grasp" if step.error else "lifted nothing"))
        cv2.putText(img, f"step {k + 1}: {what}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
        tree = viz.draw_relation_graph(rel, det.classes, class_names, size=rgb.shape[:2])
        panels.append(np.concatenate([img, tree], 0))
    strip = viz.hstack(panels) if panels else np.zeros((8, 8, 3), np.uint8)
    cap = np.full((22, strip.shape[1], 3), 255, np.uint8)
    cv2.putText(cap, f"{result.kind} scene {result.index}, target {result.target_class}: "
                f"{'success' if result.success else result.cause}", (4, 15),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([cap, strip], 0)


def run_benchmark(perceivers: dict, episodes: int, seed: int, kinds, max_steps=None,
                  progress: bool = True, strip_kind: str = "familiar"):
    """Run every row on the same scenes -> (results {row: [EpisodeResult]}, strip episode,
    seconds per row)."""
    from mtgrasp_jax.sim.episode import run_episode
    from mtgrasp_jax.sim.scenes import generate_scene

    bar = Progress(episodes * len(kinds) * len(perceivers), progress)
    results = {name: [] for name in perceivers}
    seconds = {name: 0.0 for name in perceivers}
    strip = None
    for kind in kinds:
        for i in range(episodes):
            scene = generate_scene(kind, seed, i)
            for name, perceive in perceivers.items():
                keep = strip is None and kind == (strip_kind if strip_kind in kinds
                                                  else kinds[0])
                t0 = time.time()
                r = run_episode(scene, perceive, max_steps=max_steps, keep_frames=keep)
                seconds[name] += time.time() - t0
                if keep:
                    strip = r
                results[name].append(r)
                bar.update(f"{name} {kind} {i + 1}: {'ok' if r.success else r.cause}")
    bar.close()
    return results, strip, seconds


def main(argv=None) -> int:
    from mtgrasp_jax.sim.scenes import SCENE_TYPES

    p = argparse.ArgumentParser(prog="python -m mtgrasp_jax.sim.benchmark",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", default=None,
                   help="training workdir or exported folder (without: ground truth only)")
    p.add_argument("--episodes", type=int, default=32, help="per scene type (default 32)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scene-types", nargs="+", choices=SCENE_TYPES, default=list(SCENE_TYPES))
    p.add_argument("--rows", nargs="+", choices=ROWS, default=None,
                   help="default: all three with --ckpt, else ground-truth")
    p.add_argument("--max-steps", type=int, default=None,
                   help="steps per episode (default: the scene's objects + 3)")
    p.add_argument("--score", type=float, default=0.5, help="detection score threshold")
    p.add_argument("--out", default=None, help="JSON file")
    p.add_argument("--strip", default=None, help="picture strip of one episode (PNG)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error("--episodes must be >= 1")
    rows = a.rows or (list(ROWS) if a.ckpt else ["ground-truth"])
    if a.ckpt is None and set(rows) - {"ground-truth"}:
        p.error("the model rows need --ckpt")
    out = Path(a.out or (Path(a.ckpt) / "sim_benchmark.json" if a.ckpt
                         else "runs/sim_benchmark.json"))
    strip_path = Path(a.strip or out.with_name(out.stem + "_strip.png"))
    from mtgrasp_jax.labels import SIM_CLASSES
    from mtgrasp_jax.sim.perception import GroundTruthPerception, ModelPerception, NoReasoning

    try:
        perceivers, exported = {}, None
        if a.ckpt is not None and set(rows) & {"model", "no-reasoning"}:
            model, exported = load_exported(a.ckpt)
            if tuple(model.class_names) != SIM_CLASSES:
                raise ValueError(f"--ckpt {a.ckpt}: the model's classes are not the "
                                 "simulator's (train it with configs/sim.py)")
            mp = ModelPerception(model, a.score)
            perceivers.update({"model": mp, "no-reasoning": NoReasoning(mp)})
        perceivers["ground-truth"] = GroundTruthPerception()
        perceivers = {r: perceivers[r] for r in rows}
        t0 = time.time()
        results, strip, seconds = run_benchmark(perceivers, a.episodes, a.seed,
                                                list(a.scene_types), a.max_steps,
                                                not a.no_progress)
    except (SimUnavailable, OSError, ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    wall = time.time() - t0
    table = summarise(results, list(a.scene_types))
    print(f"Table III in simulation: target taken out, successes / episodes "
          f"(seed {a.seed}, {a.episodes} per scene type)")
    print(format_table(table, rows))
    print(format_causes(table, rows))
    timings = {r: step_timings(results[r]) for r in rows}
    for r in rows:
        t = timings[r]
        print(f"time per step ({r}, {t.get('steps', 0)} steps): " + ", ".join(
            f"{k} {1000 * t[k]:.0f} ms" for k in ("render", "inference", "runtime", "physics")
            if k in t) + f"; {seconds[r]:.0f} s in all")
    report = {
        "benchmark": "mtgrasp_jax.sim.benchmark", "seed": a.seed, "episodes": a.episodes,
        "max_steps": a.max_steps, "ckpt": a.ckpt, "exported": exported, "rows": rows,
        "score_threshold": a.score, "table": table, "timings_per_step_s": timings,
        "seconds_per_row": {r: round(s, 1) for r, s in seconds.items()},
        "wall_seconds": round(wall, 1),
        "episodes_detail": {r: [e.to_json() for e in results[r]] for r in rows},
    }
    print(f"benchmark wall time {wall:.0f} s (scene generation included)")
    write_json_atomic(out, report)
    print(f"wrote {out}")
    if strip is not None:
        from mtgrasp_jax.viz import save_image

        save_image(strip_path, episode_strip(strip, SIM_CLASSES))
        print(f"wrote {strip_path} ({strip.kind} scene {strip.index}, row {rows[0]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
