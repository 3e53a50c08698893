"""``weights import-authors`` on the authors' other checkpoint formats and on bad files.

The paper-era format (ZhangHanbo/Visual-Manipulation-Relationship-Network-Pytorch@a2f7b43 and its
``pytorch0.4.0_oldversion`` branch, whose PyTorch 0.4.0 files have no ``num_batches_tracked``)
imports; the later code's (their ``pytorch1.0`` branch) is named in one line; empty, unreadable,
integer-valued files, negative running variances and unusable ``--out`` paths are one line each,
with nothing written. The state dicts are built here: the paper-era keys from the network's
conversion rules (their names and shapes are checked against the authors' modules in
``test_authors_import.py``), the later ones by renaming those modules as the ``pytorch1.0`` code
registers them (``model/basenet/resnet.py``: ``FeatExt`` = ResNet with ``conv1``, ``bn1``,
``layer1``-``layer4`` (the object head's conv5, stride 1) and ``fc``; ``model/FasterRCNN.py``:
``RCNN_rpn``, ``RCNN_cls_score``, ``RCNN_bbox_pred``; ``model/Detectors.py``:
``VMRN_rel_top_*`` = a deep copy of ``FeatExt.layer4``, a Sequential of blocks;
``model/FCGN.py``: ``FCGN_classifier``).
"""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

from mtgrasp_jax.weights import authors as A
from mtgrasp_jax.weights import authors_workdir as AW
from mtgrasp_jax.weights.cli import main as weights_main
from mtgrasp_jax.weights.layout import WeightsError


def tiny_import_config(root):
    """The tiny network of configs/vmrd.py's layout, with the authors' two hidden relation
    layers and a grasp trunk of width C4 / 4."""
    from tiny_setup import tiny_paper_config

    cfg = tiny_paper_config(root)
    cfg.model.relation.hidden = (16, 16)
    cfg.model.grasp.head_width = 16
    return cfg


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """(folder with conf.json, the paper-era state dict with num_batches_tracked)."""
    t = tmp_path_factory.mktemp("formats")
    cfg = tiny_import_config(t / "root")
    _, _, rules = AW.network_rules(cfg)
    rng = np.random.default_rng(0)
    sd = {}
    for key, shape in A.expected_authors_keys(rules, optional=True).items():
        if key.endswith("num_batches_tracked"):
            sd[key] = np.array(5, np.int64)
        elif key.endswith("running_var"):
            sd[key] = rng.uniform(0.5, 2.0, shape).astype(np.float32)
        else:
            sd[key] = rng.normal(0.0, 0.1, shape).astype(np.float32)
    (t / "conf.json").write_text(cfg.to_json_best_effort(indent=2))
    return t, sd


# The pytorch1.0 branch's module names for the paper-era ones (module docstring).
LATER_NAMES = [
    (r"^VMRN_base\.0\.", "FeatExt.conv1."), (r"^VMRN_base\.1\.", "FeatExt.bn1."),
    (r"^VMRN_base\.4\.", "FeatExt.layer1."), (r"^VMRN_base\.5\.", "FeatExt.layer2."),
    (r"^VMRN_base\.6\.", "FeatExt.layer3."), (r"^VMRN_obj_top\.0\.", "FeatExt.layer4."),
    (r"^VMRN_rel_top_(o1|o2|union)\.0\.", r"VMRN_rel_top_\1."),
    (r"^VMRN_obj_rpn\.", "RCNN_rpn."), (r"^VMRN_obj_cls_score\.", "RCNN_cls_score."),
    (r"^VMRN_obj_bbox_pred\.", "RCNN_bbox_pred."), (r"^MGN_classifier\.", "FCGN_classifier."),
]


def later_state_dict(sd):
    out = {}
    for key, v in sd.items():
        for pattern, name in LATER_NAMES:
            key = re.sub(pattern, name, key)
        out[key] = v
    c5 = sd["VMRN_obj_cls_score.weight"].shape[1]
    out["FeatExt.fc.weight"] = np.zeros((1000, c5), np.float32)   # ImageNet's, unused
    out["FeatExt.fc.bias"] = np.zeros((1000,), np.float32)
    return out


def run(capsys, *args):
    rc = weights_main(["import-authors", *map(str, args)])
    out, err = capsys.readouterr()
    return rc, out, err


def one_line_error(rc, out, err):
    assert rc == 2 and out == "", (rc, out, err)
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err[len("error: "):].rstrip("\n")


def test_later_checkpoint_is_named_in_one_line(setup, tmp_path, capsys):
    t, sd = setup
    later = later_state_dict(sd)
    assert len(later) == len(sd) + 2 and not any(k.startswith("VMRN_base.") for k in later)
    src = tmp_path / "all_in_one_pytorch1.npz"
    np.savez(src, **later)
    wd = tmp_path / "wd"
    msg = one_line_error(*run(capsys, src, "--out", wd, "--config", t / "conf.json"))
    assert msg.startswith(f"{src} is a checkpoint of the authors' later code (their pytorch1.0 "
                          "branch), not of the paper-era code")
    for fact in ("a2f7b43 and the pytorch0.4.0_oldversion branch",
                 "FeatExt.conv1/bn1/layer1-layer4", "VMRN_base.* and VMRN_obj_top.0.*",
                 "RCNN_rpn, RCNN_cls_score, RCNN_bbox_pred and FCGN_classifier",
                 "one Sequential level fewer", "unused FeatExt.fc", "conv5 at stride 1",
                 "RoIAlign 7x7 averaged to 6x6 so 144 grasp anchors per RoI",
                 "both relation directions averaged", "600-pixel input"):
        assert fact in msg, fact
    assert "missing" not in msg and not wd.exists()
    # nn.DataParallel's "module." prefix, and the converter's own entry point
    _, _, rules = AW.network_rules(AW.load_config_file(t / "conf.json"))
    with pytest.raises(WeightsError) as e:
        A.convert_authors_state_dict({f"module.{k}": v for k, v in later.items()}, rules,
                                     source="x.pth")
    assert str(e.value).startswith("x.pth is a checkpoint of the authors' later code")
    assert "\n" not in str(e.value)
    # The paper-era file is not taken for a later one, even with a stray later key.
    assert A.later_format_problem(sd) is None
    assert A.later_format_problem(dict(sd, **{"FeatExt.fc.bias": np.zeros(3)})) is None


def test_old_version_files_without_num_batches_tracked_import(setup, tmp_path, capsys):
    """The pytorch0.4.0_oldversion branch's files (PyTorch 0.4.0: no num_batches_tracked)."""
    from mtgrasp_jax.workdir import restore_workdir

    t, sd = setup
    old = {k: v for k, v in sd.items() if not k.endswith("num_batches_tracked")}
    assert len(old) < len(sd)
    src = tmp_path / "old.npz"
    np.savez(src, **old)
    rc, out, err = run(capsys, src, "--out", tmp_path / "wd", "--config", t / "conf.json")
    assert rc == 0, err
    info = json.loads((tmp_path / "wd" / "imported.json").read_text())
    assert info["keys_read"] == len(old) and info["keys_ignored"] == 0
    _, _, v = restore_workdir(tmp_path / "wd")
    np.testing.assert_array_equal(np.asarray(v["frozen"]["backbone"]["stem"]["bn1"]["var"]),
                                  sd["VMRN_base.1.running_var"])


def test_empty_and_unreadable_files_one_line(setup, tmp_path, capsys):
    t, _ = setup
    (tmp_path / "zero.npz").write_bytes(b"")
    np.savez(tmp_path / "none.npz")
    (tmp_path / "text.npz").write_text("VMRN_base.0.weight = ...\n")
    (tmp_path / "zero.pth").write_bytes(b"")
    cases = {"zero.npz": "an empty file (0 bytes), not an .npz state dict",
             "none.npz": "an .npz without any array (an empty state dict)",
             "text.npz": "a text file (it begins 'VMRN_base.0.weight = ...'), not an .npz",
             "zero.pth": "an empty file (0 bytes), not a PyTorch state dict"}
    for name, message in cases.items():
        src = tmp_path / name
        msg = one_line_error(*run(capsys, src, "--out", tmp_path / "wd", "--config",
                                  t / "conf.json"))
        assert msg.startswith(f"{src}: {message}"), msg
    assert not (tmp_path / "wd").exists()


def test_out_paths_are_checked_before_the_source_is_read(setup, tmp_path, capsys):
    t, sd = setup
    (tmp_path / "a_file").write_text("mine")
    src = tmp_path / "zero.npz"
    src.write_bytes(b"")   # would be refused too: the --out check comes first
    below = tmp_path / "a_file" / "wd"
    msg = one_line_error(*run(capsys, src, "--out", below, "--config", t / "conf.json"))
    assert msg == f"--out {below}: {tmp_path / 'a_file'} is a file, not a folder"
    msg = one_line_error(*run(capsys, src, "--out", tmp_path / "a_file", "--force"))
    assert msg == f"--out {tmp_path / 'a_file'}: is a file, not a folder"
    assert (tmp_path / "a_file").read_text() == "mine"
    assert sorted(os.listdir(tmp_path)) == ["a_file", "zero.npz"]


def test_force_replaces_only_an_earlier_import(setup, tmp_path, capsys):
    """--force replaces an earlier import; never a folder of other content, nor an imported
    workdir that training went on in (a checkpoint of another step)."""
    t, sd = setup
    src = tmp_path / "a.npz"
    np.savez(src, **sd)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    msg = one_line_error(*run(capsys, src, "--out", mine, "--config", t / "conf.json",
                              "--force"))
    assert msg == (f"--out {mine}: a folder that is not an earlier import (no imported.json); "
                   "the import replaces it whole, so name a new folder")
    assert os.listdir(mine) == ["notes.txt"]

    wd = tmp_path / "wd"
    rc, _, err = run(capsys, src, "--out", wd, "--config", t / "conf.json")
    assert rc == 0, err
    assert AW.earlier_import(wd)
    rc, _, err = run(capsys, src, "--out", wd, "--config", t / "conf.json", "--force")
    assert rc == 0, err
    (wd / "checkpoints" / "4").mkdir()   # as a run resumed in it would leave
    msg = one_line_error(*run(capsys, src, "--out", wd, "--config", t / "conf.json",
                              "--force"))
    assert msg.startswith(f"--out {wd}: a training workdir (it holds config.json), not a "
                          "folder the import made")
    assert (wd / "checkpoints" / "4").is_dir()
    assert AW.not_an_earlier_import(wd) == "checkpoints/ it holds 4"


@pytest.mark.parametrize("case", ["int64", "negative_var"])
def test_integer_weights_and_negative_variances_are_refused(setup, tmp_path, capsys, case):
    t, sd = setup
    bad = dict(sd)
    if case == "int64":
        bad["MGN_top.0.conv1.weight"] = np.ones(sd["MGN_top.0.conv1.weight"].shape, np.int64)
        bad["VMRN_obj_cls_score.bias"] = np.zeros(sd["VMRN_obj_cls_score.bias"].shape, np.int64)
        want = ("2 key(s) hold values that are not floating point (int64: "
                "VMRN_obj_cls_score.bias, MGN_top.0.conv1.weight); weights are floats and are "
                "not cast from other types")
    else:
        var = sd["VMRN_rel_cls_score.bn1.running_var"].copy()
        var[2] = -1.0
        bad["VMRN_rel_cls_score.bn1.running_var"] = var
        want = ("1 BatchNorm running_var key(s) hold negative variances "
                "(VMRN_rel_cls_score.bn1.running_var)")
    src = tmp_path / "bad.npz"
    np.savez(src, **bad)
    msg = one_line_error(*run(capsys, src, "--out", tmp_path / "wd", "--config",
                              t / "conf.json"))
    assert msg == f"{src}: {want}"
    assert not (tmp_path / "wd").exists()


def test_a_failed_write_is_one_line_and_leaves_nothing(setup, tmp_path, capsys, monkeypatch):
    """A full disk while the checkpoint is written: one line, no --out, no temporary folder."""
    from mtgrasp_jax.train_state.checkpoint import Checkpointer

    t, sd = setup
    src = tmp_path / "a.npz"
    np.savez(src, **sd)

    def full_disk(self, *args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Checkpointer, "save", full_disk)
    wd = tmp_path / "wd"
    msg = one_line_error(*run(capsys, src, "--out", wd, "--config", t / "conf.json"))
    assert msg == f"--out {wd}: cannot write it (No space left on device)"
    assert sorted(os.listdir(tmp_path)) == ["a.npz"]
