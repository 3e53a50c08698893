"""``model/network.py`` composes the stages and leaves their work to them: while ``predict`` is
traced, control comes back to network.py at most ``MAX_RETURNS`` times after the module's setup
(one return per stage call: the image normalisation and backbone, the RPN, the object branch,
the duplicate head, the grasp branch, OP2L). The count follows the Python frames of the package
(``sys.settrace``) under ``jax.eval_shape``, for both tiny configs (the synthetic default's
layout with every optional head, and the paper's)."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest
from tiny_setup import tiny_config, tiny_paper_config

import mtgrasp_jax
from mtgrasp_jax.model.network import MultiTaskNet, build_model

MAX_RETURNS = 8
PACKAGE = str(Path(mtgrasp_jax.__file__).parent)
NETWORK = str(Path(PACKAGE) / "model" / "network.py")


def files_entered(fn) -> list[str]:
    """The package files control is in while ``fn()`` runs, consecutive repeats merged; a
    frame of network.py's ``setup`` (building the stages) is "setup"."""
    seq = []

    def tracer(frame, event, arg):
        if event == "call":
            f = frame
        elif event == "return" and frame.f_back is not None:
            f = frame.f_back
        else:
            return tracer
        name = f.f_code.co_filename
        if name.startswith(PACKAGE):
            where = "setup" if name == NETWORK and f.f_code.co_name == "setup" else name
            if not seq or seq[-1] != where:
                seq.append(where)
        return tracer

    sys.settrace(tracer)
    try:
        fn()
    finally:
        sys.settrace(None)
    return seq


def returns_after_setup(seq) -> int:
    last = max((i for i, x in enumerate(seq) if x == "setup"), default=-1)
    return seq[last + 1:].count(NETWORK) - 1


def test_returns_after_setup_counts_the_visits_to_network_py():
    other = str(Path(PACKAGE) / "perception" / "rpn.py")
    seq = ["setup", other, "setup", NETWORK, other, NETWORK, other, NETWORK]
    assert returns_after_setup(seq) == 2


@pytest.mark.parametrize("make", [tiny_config, tiny_paper_config], ids=["synthetic", "paper"])
def test_predict_comes_back_to_network_py_once_per_stage(make, tiny_root):
    cfg = make(tiny_root)
    cfg.model.dedup.enabled = True      # every optional stage takes part
    model = build_model(cfg)
    h, w = cfg.data.canvas
    images = jnp.zeros((1, h, w, 3), jnp.float32)
    size = jnp.array([[h, w]], jnp.int32)
    variables = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), images, size,
                                                  method=MultiTaskNet.predict))
    seq = files_entered(lambda: jax.eval_shape(
        lambda v: model.apply(v, images, size, method=MultiTaskNet.predict), variables))
    assert "setup" in seq and NETWORK in seq
    n = returns_after_setup(seq)
    assert 1 <= n <= MAX_RETURNS, [Path(s).name for s in seq]
