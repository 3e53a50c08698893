"""Exact resume: a run interrupted after a checkpoint and restarted logs the same losses as an
uninterrupted run; a non-finite loss stops training and leaves the last checkpoint intact."""

import json

import numpy as np
import pytest

from mtgrasp_jax.training import loop


def _log(workdir):
    lines = (workdir / "metrics.jsonl").read_text().splitlines()
    return {d["step"]: d for d in map(json.loads, lines)}


def test_interrupted_run_resumes_with_identical_losses(tiny, tmp_path):
    tiny.train.num_steps = 6
    tiny.train.checkpoint_every = 2
    loop.train(tiny, tmp_path / "straight")
    with pytest.raises(RuntimeError, match="simulated crash"):
        loop.train(tiny, tmp_path / "resumed", crash_after_step=3)  # checkpoint at 2, lost 3
    assert (tmp_path / "resumed" / "config.json").exists()
    loop.train(tiny, tmp_path / "resumed")
    a, b = _log(tmp_path / "straight"), _log(tmp_path / "resumed")
    for s in range(3, 7):
        for k in ("loss", "rpn_cls", "rcnn_cls", "grasp_cls", "relation"):
            np.testing.assert_allclose(b[s][k], a[s][k], rtol=1e-5, err_msg=f"step {s} {k}")


def test_non_finite_loss_stops_with_named_step_and_keeps_checkpoint(tiny, tmp_path, monkeypatch):
    tiny.train.num_steps = 6
    tiny.train.checkpoint_every = 2
    real = loop.make_train_iterator

    class Poisoned:
        at = 3           # the poisoned batch

        def __init__(self, it):
            self.it, self.n = it, 0

        def __next__(self):
            b = next(self.it)
            self.n += 1
            if self.n == self.at:
                b = dict(b, image=np.full_like(b["image"], np.nan))
            return b

        def get_state(self):
            return self.it.get_state()

        def set_state(self, s):
            self.it.set_state(s)

    monkeypatch.setattr(loop, "make_train_iterator", lambda c, r: Poisoned(real(c, r)))
    with pytest.raises(loop.NonFiniteLossError, match=r"step 3: .*loss=nan") as e:
        loop.train(tiny, tmp_path / "w")
    ckpts = sorted(p.name for p in (tmp_path / "w" / "checkpoints").iterdir())
    assert ckpts == ["2"], ckpts
    assert str(e.value).endswith(f"training stopped, the last checkpoint (step 2, "
                                 f"{(tmp_path / 'w' / 'checkpoints' / '2').absolute()}) is "
                                 "intact")
    # a loss that is non-finite before the first checkpoint: the message says none was saved
    # (it said "the last checkpoint (None) is intact")
    Poisoned.at = 1
    with pytest.raises(loop.NonFiniteLossError) as e:
        loop.train(tiny, tmp_path / "fresh")
    assert str(e.value).startswith("non-finite loss at step 1: loss=nan")
    assert str(e.value).endswith("training stopped, no checkpoint was saved (the first is at "
                                 "step 2; nothing to resume from)")
    assert list((tmp_path / "fresh" / "checkpoints").iterdir()) == []
