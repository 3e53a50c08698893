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
writes the JSON (``--out``, default ``<workdir>/sim_benchmark.json``,
``<exported folder>_sim_benchmark.json`` beside an exported folder, or
``runs/sim_benchmark.json``) and a picture strip of one episode (``--strip``, default beside the
JSON): at each step the RGB image with the detections, each one's selected grasp (none for a
detection without a grasp candidate), the executed grasp and the tree.

Every argument is checked before any scene is generated or anything exported (exit status 2,
one line): counts within their bounds (``--episodes`` at most ``MAX_EPISODES``, ``--max-steps``
1 to ``MAX_STEPS``, ``--seed`` 0 to 2**31 - 1, ``--score`` in [0, 1)); ``--out`` and
``--strip`` files that can be written, and that replace only a file this command wrote before
(a JSON of this benchmark, the strip it names); ``--ckpt`` a model of the simulator's classes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mtgrasp_jax.atomic import write_json_atomic
from mtgrasp_jax.sim.cli import (
    MAX_SEED,
    bounded_int,
    fail,
    output_file_problem,
    unit_fraction,
)
from mtgrasp_jax.sim.gl import SimUnavailable

PAPER = {"cluttered": 90.6, "familiar": 71.9, "complex": 59.4}
PAPER_CASCADED = {"cluttered": 43.8, "familiar": 28.1, "complex": 6.3}
TITLES = {"cluttered": "cluttered scenes", "familiar": "familiar stacking (2-5)",
          "complex": "complex stacking (6-9)"}
ROWS = ("model", "no-reasoning", "ground-truth")
BENCHMARK = "mtgrasp_jax.sim.benchmark"    # the report's marker ("benchmark" key)
MAX_EPISODES = 1000       # per scene type (the paper: 32)
MAX_STEPS = 100           # per episode (the default: the scene's objects + 3, at most 12)


def model_classes(ckpt) -> tuple[str, ...] | None:
    """The class list of ``--ckpt`` without loading or exporting anything: an exported
    folder's ``metadata.json`` ``class_names``, else a training workdir's ``config.json``
    (``data.classes``); None when neither can be read (the export then says why)."""
    from mtgrasp_jax.defaults import load_saved_config
    from mtgrasp_jax.labels import class_list_by_name

    ckpt = Path(ckpt)
    try:
        if (ckpt / "metadata.json").is_file():
            names = json.loads((ckpt / "metadata.json").read_text())["class_names"]
            return tuple(str(n) for n in names)
        return tuple(class_list_by_name(load_saved_config(ckpt).data.classes))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def checkpoint_problem(ckpt, model_rows: bool = True) -> str | None:
    """Why ``--ckpt`` cannot be used, found before anything is exported or loaded: an empty
    path, not a folder, neither a training workdir nor an exported folder, an unreadable
    export's metadata, or (``model_rows``) a model of other classes than the simulator's;
    None otherwise."""
    from mtgrasp_jax.labels import SIM_CLASSES
    from mtgrasp_jax.runtime.exported import FORMAT

    if not str(ckpt):
        return "--ckpt: empty path"
    if any(ord(c) < 32 or ord(c) == 127 for c in str(ckpt)):
        return f"--ckpt {str(ckpt)!r}: the name holds a control character"
    path = Path(ckpt)
    try:
        path.is_dir()
    except (OSError, ValueError) as e:        # a name too long, ...
        return f"--ckpt {ckpt}: not a usable path ({getattr(e, 'strerror', None) or e})"
    if not path.is_dir():
        return f"--ckpt {ckpt}: " + ("is not a folder" if path.exists() else "no such folder")
    if not model_rows:
        return None
    meta = path / "metadata.json"
    if meta.is_file():
        try:
            m = json.loads(meta.read_text())
            ok = (isinstance(m, dict) and m.get("format") == FORMAT
                  and isinstance(m.get("class_names"), list))
        except (OSError, ValueError):
            ok = False
        if not ok:
            return (f"--ckpt {ckpt}: {meta} is not the metadata of a model exported by "
                    "python -m mtgrasp_jax.export")
    elif not (path / "config.json").is_file():
        return (f"--ckpt {ckpt}: neither a training workdir (no config.json) nor an exported "
                "model (no metadata.json)")
    names = model_classes(ckpt)
    if names is not None and names != SIM_CLASSES:
        return (f"--ckpt {ckpt}: the model's classes are not the simulator's ({len(names) - 1} "
                f"classes: {', '.join(names[1:4])}{', ...' if len(names) > 4 else ''}; train "
                "it with configs/sim.py)")
    return None


def default_out(ckpt) -> str:
    """The default ``--out``: ``<workdir>/sim_benchmark.json`` for a training workdir,
    ``<folder>_sim_benchmark.json`` beside an exported folder (whose content the export owns),
    ``runs/sim_benchmark.json`` without ``--ckpt``."""
    if not ckpt:
        return str(Path("runs") / "sim_benchmark.json")
    path = Path(os.path.abspath(ckpt))
    if (path / "metadata.json").is_file():
        return str(path.parent / f"{path.name}_sim_benchmark.json")
    return str(Path(ckpt) / "sim_benchmark.json")


def _is_benchmark_json(path) -> dict | None:
    """The report at ``path`` when it is one this command wrote, else None."""
    try:
        report = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return report if isinstance(report, dict) and report.get("benchmark") == BENCHMARK else None


def _may_replace_strip(out, strip) -> bool:
    """An existing strip is replaced only when the benchmark JSON at ``out`` names it (or, for
    a JSON of an earlier version without the key, when it is the default beside it)."""
    report = _is_benchmark_json(out)
    if report is None:
        return False
    default = Path(out).with_name(Path(out).stem + "_strip.png")
    named = report.get("strip", str(default))
    return isinstance(named, str) and os.path.abspath(named) == os.path.abspath(strip)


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
    try:
        return ExportedModel.load(folder), str(folder)
    except Exception as e:   # a broken export: JSON, npz, StableHLO errors ...
        text = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise ValueError(f"--ckpt {ckpt}: cannot load the exported model in {folder} "
                         f"({text})") from None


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
    """(H, W, 3) RGB: one panel per step (the detections, each one's selected grasp, the
    executed grasp in white, the tree), side by side, with a caption. A detection without a
    grasp candidate (``Detections.has_grasp``) gets its box and label only."""
    import cv2

    from mtgrasp_jax import viz
    from mtgrasp_jax.labels import combine_directions
    from mtgrasp_jax.runtime.grasp_selection import select_detection_grasps

    panels = []
    for k, (rgb, det, grasp) in enumerate(result.frames):
        n = len(det)
        rel = (np.argmax(combine_directions(det.relation_probs), -1) if n
               else np.zeros((0, 0), np.int64))
        chosen = select_detection_grasps(det)          # no row for an object without a grasp
        img = viz.draw_scene(rgb, det.boxes, det.classes, class_names, grasps=chosen.grasps,
                             grasp_owner=chosen.owner, relations=rel, scores=det.scores)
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


def _parser() -> argparse.ArgumentParser:
    from mtgrasp_jax.sim.scenes import SCENE_TYPES

    p = argparse.ArgumentParser(prog="python -m mtgrasp_jax.sim.benchmark",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", default=None,
                   help="training workdir or exported folder (without: ground truth only)")
    p.add_argument("--episodes", type=bounded_int(1, MAX_EPISODES), default=32,
                   help=f"per scene type (default 32, at most {MAX_EPISODES})")
    p.add_argument("--seed", type=bounded_int(0, MAX_SEED), default=0,
                   help=f"scene seed, 0 to {MAX_SEED} (default 0)")
    p.add_argument("--scene-types", nargs="+", choices=SCENE_TYPES, default=list(SCENE_TYPES))
    p.add_argument("--rows", nargs="+", choices=ROWS, default=None,
                   help="default: all three with --ckpt, else ground-truth")
    p.add_argument("--max-steps", type=bounded_int(1, MAX_STEPS), default=None,
                   help=f"steps per episode, 1 to {MAX_STEPS} (default: the scene's objects + 3)")
    p.add_argument("--score", type=unit_fraction, default=0.5,
                   help="detection score threshold, in [0, 1) (default 0.5)")
    p.add_argument("--out", default=None,
                   help="JSON file (default <workdir>/sim_benchmark.json, "
                        "<exported folder>_sim_benchmark.json or runs/sim_benchmark.json); an "
                        "existing file is replaced only if this command wrote it")
    p.add_argument("--strip", default=None,
                   help="picture strip of one episode (default <out stem>_strip.png beside "
                        "the JSON)")
    p.add_argument("--no-progress", action="store_true")
    return p


def _check_args(p: argparse.ArgumentParser, a):
    """The rows, whether they need the model, the JSON and the strip paths of the parsed
    arguments ``a``, and a one-line problem (None when there is none); ``p.error`` on a usage
    error."""
    for name, values in (("--scene-types", a.scene_types), ("--rows", a.rows or [])):
        twice = sorted({v for v in values if values.count(v) > 1})
        if twice:
            p.error(f"{name}: {', '.join(twice)} given more than once")
    rows = a.rows or (list(ROWS) if a.ckpt else ["ground-truth"])
    if a.ckpt is None and set(rows) - {"ground-truth"}:
        p.error("the model rows need --ckpt")
    model_rows = a.ckpt is not None and bool(set(rows) & {"model", "no-reasoning"})
    problem = None if a.ckpt is None else checkpoint_problem(a.ckpt, model_rows)
    out_arg = a.out if a.out is not None else default_out(a.ckpt)
    problem = problem or output_file_problem(out_arg, "--out", _is_benchmark_json)
    out = strip_path = None
    if problem is None:
        out = Path(out_arg)
        strip_arg = a.strip if a.strip is not None else str(
            out.with_name(out.stem + "_strip.png"))
        strip_path = Path(strip_arg)
        problem = output_file_problem(strip_arg, "--strip",
                                      lambda s: _may_replace_strip(out_arg, s),
                                      "is not the strip of the benchmark JSON at --out")
    if problem is None and os.path.abspath(strip_path) == os.path.abspath(out):
        problem = f"--strip {strip_path}: the same file as --out"
    if problem is None and os.path.splitext(strip_path)[1]:
        import cv2

        if not cv2.haveImageWriter(str(strip_path)):
            problem = (f"--strip {strip_path}: not a picture file name (.png, .jpg, ...; "
                       "without an extension PNG is written)")
    return rows, model_rows, out, strip_path, problem


def _perceivers(a, rows, model_rows: bool):
    """The perception of each row, the exported model's description (None without a model)
    and a one-line problem (None when the model loads and has the simulator's classes)."""
    from mtgrasp_jax.labels import SIM_CLASSES
    from mtgrasp_jax.sim.perception import GroundTruthPerception, ModelPerception, NoReasoning

    perceivers, exported = {}, None
    if model_rows:
        try:
            model, exported = load_exported(a.ckpt)
        except (OSError, ValueError) as e:
            return None, None, str(e)
        if tuple(model.class_names) != SIM_CLASSES:
            return None, None, (f"--ckpt {a.ckpt}: the model's classes are not the simulator's "
                                "(train it with configs/sim.py)")
        mp = ModelPerception(model, a.score)
        perceivers.update({"model": mp, "no-reasoning": NoReasoning(mp)})
    perceivers["ground-truth"] = GroundTruthPerception()
    return {r: perceivers[r] for r in rows}, exported, None


def main(argv=None) -> int:
    from mtgrasp_jax.labels import SIM_CLASSES

    p = _parser()
    a = p.parse_args(argv)
    rows, model_rows, out, strip_path, problem = _check_args(p, a)
    if problem is not None:
        return fail(problem)
    perceivers, exported, problem = _perceivers(a, rows, model_rows)
    if problem is not None:
        return fail(problem)
    try:
        t0 = time.time()
        results, strip, seconds = run_benchmark(perceivers, a.episodes, a.seed,
                                                list(a.scene_types), a.max_steps,
                                                not a.no_progress)
    except (SimUnavailable, OSError, ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    wall = time.time() - t0
    report = _report(a, rows, results, seconds, wall, exported,
                     str(strip_path) if strip is not None else None)
    print(f"benchmark wall time {wall:.0f} s (scene generation included)")
    from mtgrasp_jax.viz import save_image

    try:
        write_json_atomic(out, report)
        print(f"wrote {out}")
        if strip is not None:
            save_image(strip_path, episode_strip(strip, SIM_CLASSES))
            print(f"wrote {strip_path} ({strip.kind} scene {strip.index}, row {rows[0]})")
    except OSError as e:
        print(f"error: cannot write the results: {e}", file=sys.stderr)
        return 1
    return 0


def _report(a, rows, results, seconds, wall: float, exported, strip: str | None) -> dict:
    """Print Table III, the failure causes and the step timings; -> the JSON report."""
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
    return {
        "benchmark": BENCHMARK, "strip": strip,
        "seed": a.seed, "episodes": a.episodes,
        "max_steps": a.max_steps, "ckpt": a.ckpt, "exported": exported, "rows": rows,
        "score_threshold": a.score, "table": table, "timings_per_step_s": timings,
        "seconds_per_row": {r: round(s, 1) for r, s in seconds.items()},
        "wall_seconds": round(wall, 1),
        "episodes_detail": {r: [e.to_json() for e in results[r]] for r in rows},
    }


if __name__ == "__main__":
    sys.exit(main())
