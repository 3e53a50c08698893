"""Plain-text tables laid out like the paper's Tables I and II.

``format_table_i`` / ``format_table_ii`` / ``format_per_class`` / ``format_report`` take the
dict returned by ``metrics.evaluate_predictions`` (percentages; docs/metrics.md defines each
metric) and return text. Nothing here computes a metric or reads a file.
"""

from __future__ import annotations

from collections.abc import Sequence


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], title: str) -> str:
    cols = list(zip(header, *rows, strict=True))
    widths = [max(len(c) for c in col) for col in cols]
    fmt = lambda cells: " | ".join(
        c.ljust(w) if k == 0 else c.rjust(w) for k, (c, w) in enumerate(zip(cells, widths,
                                                                          strict=True)))
    rule = "-+-".join("-" * w for w in widths)
    return "\n".join([title, fmt(header), rule, *(fmt(r) for r in rows)])


def _pct(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def format_table_i(metrics: dict, setting: str = "this run") -> str:
    """Paper Table I (perception): mAP with grasp, plus detection mAP (VOC07 and all points).

    A ``"fps"`` entry in ``metrics``, when present, fills the speed column.
    """
    header = ["Setting", "mAP with grasp (%)", "det. mAP VOC07 (%)", "det. mAP all-pts (%)",
              "Speed (FPS)"]
    fps = metrics.get("fps")
    row = [setting, _pct(metrics["map_with_grasp"]), _pct(metrics["det_map_voc07"]),
           _pct(metrics["det_map_all_points"]), "-" if fps is None else f"{fps:.1f}"]
    return _table(header, [row], "Table I: perception")


def format_table_ii(metrics: dict, setting: str = "this run") -> str:
    """Paper Table II (reasoning): Obj. Rec., Obj. Prec., Image Acc. total and per object count."""
    counts = sorted(metrics["image_acc_by_count"], key=int)
    header = ["Setting", "Obj. Rec. (%)", "Obj. Prec. (%)", "Image Acc. (%)",
              *(f"{c} obj." for c in counts)]
    by = metrics["image_acc_by_count"]
    row = [setting, _pct(metrics["obj_recall"]), _pct(metrics["obj_precision"]),
           _pct(metrics["image_acc"]), *(f"{by[c][0]}/{by[c][1]}" for c in counts)]
    return _table(header, [row], "Table II: reasoning (Image Acc. per object count: "
                                 "correct/total)")


def format_per_class(metrics: dict) -> str:
    """Per-class AP table (classes with GT or detections only)."""
    rows = []
    for name, e in metrics["per_class"].items():
        if e["num_gt"] == 0 and e["num_det"] == 0:
            continue
        rows.append([name, str(e["num_gt"]), str(e["num_det"]), _pct(e["ap_voc07"]),
                     _pct(e["ap_all_points"]), _pct(e["ap_with_grasp"])])
    return _table(["Class", "GT", "Det", "AP VOC07", "AP all-pts", "AP with grasp"], rows,
                  "Per class (%)")


def format_report(metrics: dict, setting: str = "this run", per_class: bool = True) -> str:
    """Tables I, II (and the per-class table) separated by blank lines."""
    parts = [format_table_i(metrics, setting), format_table_ii(metrics, setting)]
    if per_class:
        parts.append(format_per_class(metrics))
    s = metrics["settings"]
    protocol = metrics.get("protocol", "ours")
    rules = ("the authors' evaluation code" if protocol == "authors" else "docs/metrics.md")
    parts.append(f"{metrics['num_images']} images; relations on detections with score > "
                 f"{s['relation_score_threshold']}; protocol: {protocol} ({rules}, "
                 "docs/metrics.md#protocols)")
    o = metrics.get("detection_outcomes")
    if o:
        missed = ", ".join(f"{name} {m}/{t}" for name, (m, t) in o["missed_by_class"].items())
        parts.append(f"Detections above the relation threshold match exactly the image's objects "
                     f"in {o['exact']} of {metrics['num_images']} images (every pair right in "
                     f"{o['exact_relations_right']}); objects missed only: {o['missed_only']}, "
                     f"extra detections only: {o['extra_only']}, both: "
                     f"{o['missed_and_extra']}. Missed objects by class: {missed or '-'}")
    g = metrics.get("gt_box_relations")
    if g:
        parts.append(f"Relation head on the ground-truth boxes: {g['pair_acc']:.1f}% of "
                     f"{g['num_pairs']} pairs, {g['image_acc']:.1f}% of {g['num_images']} "
                     f"images right; direction of related pairs {g['on_top_acc']:.1f}%")
    return "\n\n".join(parts)

