"""Reading a workdir's saved config onto today's defaults (``defaults.config_from_saved``):
the one place that fills gaps in a config, and refuses options that were removed."""

import json
from pathlib import Path

import pytest
from tiny_setup import tiny_config

from configs import get_config
from mtgrasp_jax.defaults import (
    REMOVED_OPTIONS,
    config_from_saved,
    flatten_dict,
    load_saved_config,
    paper_config,
)
from mtgrasp_jax.train_state.checkpoint import load_config as load_workdir_config
from mtgrasp_jax.train_state.checkpoint import save_config

BEFORE = Path(__file__).resolve().parents[1] / "fixtures" / "config_before_redesign.json"


@pytest.mark.parametrize("name", ["synthetic", "vmrd", "vmrd_hires"])
def test_shipped_configs_round_trip(name, tmp_path):
    c = get_config(name)
    save_config(c, tmp_path)
    assert load_workdir_config(tmp_path).to_dict() == c.to_dict()


def test_a_config_saved_before_the_redesign_reads_as_todays(tmp_path):
    """The fixture is the config.json of a tiny workdir trained before the removed options
    went (all of them saved at their "off" values): it reads as the same config today."""
    saved = json.loads(BEFORE.read_text())
    assert saved["model"]["mask"]["enabled"] is False and saved["model"]["test"]["tta_views"] == 1
    c = load_saved_config(BEFORE)
    want = tiny_config(c.data.root).to_dict()
    want["model"]["backbone"]["conv5_stride"] = 1   # no conv5 head in this network: unused
    for section in ("backbone", "rpn", "roi", "grasp"):   # as the tiny config made them
        assert c.model[section].to_dict() == want["model"][section], section
    assert c.model.dedup.enabled and c.model.relation.box_masks
    assert c.model.roi.head == "mlp" and c.data.canvas == (96, 96)
    assert "mask" not in c.model and "tta_views" not in c.model.test
    assert set(c.to_dict()) == set(paper_config().to_dict())


def test_flatten_dict_names_every_leaf_by_its_dotted_path():
    tree = {"a": {"b": 1, "c": {"d": (2, 3)}, "e": {}}, "f": None}
    assert flatten_dict(tree) == {"a.b": 1, "a.c.d": (2, 3), "f": None}
    assert flatten_dict(tree["a"], "model.") == {"model.b": 1, "model.c.d": (2, 3)}
    flat = flatten_dict(paper_config().to_dict())
    assert flat["model.rpn.hidden"] == paper_config().model.rpn.hidden
    assert not any(isinstance(v, dict) for v in flat.values())


def test_missing_fields_keep_their_defaults():
    c = config_from_saved({"train": {"lr": 0.5}, "model": {"rpn": {"hidden": 7}}})
    # fields added later read as the code was before them: the saved run was trained that way
    assert c.model.backbone.stem_pool == "pytorch" and c.model.roi.pool_mode == "align"
    assert c.model.backbone.conv5_stride == 1
    assert paper_config().model.backbone.stem_pool == "caffe"
    assert c.train.lr == 0.5 and c.model.rpn.hidden == 7
    assert c.train.momentum == paper_config().train.momentum
    assert c.model.rpn.scales == (8, 16, 32)   # lists read as tuples
    c = config_from_saved({"model": {"rpn": {"scales": [2, 4]}}})
    assert c.model.rpn.scales == (2, 4)


@pytest.mark.parametrize("key,value", [
    ("model.mask.enabled", True), ("model.semantic.enabled", True),
    ("model.roi.cls_loss", "sigmoid"), ("model.roi.balance_fg", True),
    ("model.roi.context_scale", 1.5), ("model.roi.pixel_size", 14),
    ("model.relation.pixel_source", "stem"), ("model.relation.gated_regions", True),
    ("model.test.tta_views", 4), ("model.backbone.feature_stride", 8),
    ("model.grasp.max_rois", 3), ("data.object_masks", True),
])
def test_removed_options_are_refused_when_on(key, value):
    assert key in REMOVED_OPTIONS or key.rsplit(".", 1)[0] in REMOVED_OPTIONS

    def nested(k, v):
        head, _, rest = k.partition(".")
        return {head: nested(rest, v) if rest else v}

    with pytest.raises(ValueError, match=rf"run/config.json: {key} = .*removed.*experiments-final"):
        config_from_saved(nested(key, value), "run/config.json")
    off = REMOVED_OPTIONS.get(key, REMOVED_OPTIONS.get(key.rsplit(".", 1)[0]))
    config_from_saved(nested(key, off))   # the "off" value is dropped without a word


def test_unknown_fields_and_wrong_types_name_the_file(tmp_path):
    with pytest.raises(ValueError, match=r"c.json: unknown config field model.rpn.hiden = 7"):
        config_from_saved({"model": {"rpn": {"hiden": 7}}}, "c.json")
    with pytest.raises(ValueError, match=r"c.json: model.rpn.hidden = 'wide'"):
        config_from_saved({"model": {"rpn": {"hidden": "wide"}}}, "c.json")
    bad = tmp_path / "config.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="config.json: not a JSON config"):
        load_saved_config(tmp_path)
    with pytest.raises(FileNotFoundError, match="no config.json"):
        load_saved_config(tmp_path / "nowhere")
