"""data.relation_labels: the VMRD reader's relation matrix mirrored (the default) or one-sided
as the authors' loader reads it (roi_data_layer/roibatchLoader.py at a2f7b43: the label of the
ordered pair (o1, o2) from o1's own lists, FATHER if o2 is in o1's children, else CHILD if in
its fathers, else NOREL), on a hand-written XML and on random relation sets against a
transcription of their loop; the option reaches the training records (data/sources.py)."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from configs import get_config
from mtgrasp_jax.data.sources import load_records
from mtgrasp_jax.data.vmrd import VMRDReader
from mtgrasp_jax.labels import CHILD, NONE, PARENT, mirror_relation

NAMES = ("box", "apple", "pen", "cup", "knife", "wallet")


def _object(name, node, fathers, children, k):
    nums = lambda vs: "".join(f"<num>{v}</num>" for v in vs)  # noqa: E731
    x = 10 + 20 * k
    return (f"<object><name>{name}</name><bndbox><xmin>{x}</xmin><ymin>10</ymin>"
            f"<xmax>{x + 15}</xmax><ymax>40</ymax></bndbox><index>{node}</index>"
            f"<father>{nums(fathers)}</father><children>{nums(children)}</children></object>")


def write_scenes(root: Path, scenes: dict) -> Path:
    """scenes: {id: [(class name, node id, fathers, children), ...]} -> a VMRD tree, all in
    the trainval split (80 x 160 images, no grasps)."""
    for sub in ("Annotations", "JPEGImages", "Grasps", "ImageSets/Main"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for image_id, objects in scenes.items():
        body = "".join(_object(*o, k) for k, o in enumerate(objects))
        (root / "Annotations" / f"{image_id}.xml").write_text(f"<annotation>{body}</annotation>")
        (root / "Grasps" / f"{image_id}.txt").write_text("")
        assert cv2.imwrite(str(root / "JPEGImages" / f"{image_id}.jpg"),
                           np.full((80, 160, 3), 100, np.uint8))
    (root / "ImageSets" / "Main" / "trainval.txt").write_text("\n".join(scenes) + "\n")
    return root


def their_loader(objects) -> np.ndarray:
    """Their loop over ordered pairs, written out (objects in file order, none dropped)."""
    n = len(objects)
    rel = np.zeros((n, n), np.int64)           # 0: not yet set
    for o1 in range(n):
        for o2 in range(n):
            ind_o1, ind_o2 = objects[o1][1], objects[o2][1]
            if ind_o2 == ind_o1 or rel[o1, o2] != 0:
                continue
            if ind_o2 in objects[o1][3]:
                rel[o1, o2] = 1                 # FATHER
            elif ind_o2 in objects[o1][2]:
                rel[o1, o2] = 2                 # CHILD
            else:
                rel[o1, o2] = 3                 # NOREL
    ours = {0: NONE, 1: PARENT, 2: CHILD, 3: NONE}    # the diagonal is NONE in ours
    return np.vectorize(ours.get)(rel).astype(np.int32)


def mirrored(one_sided: np.ndarray) -> np.ndarray:
    """The default's rule: a pair given on one side only gets the mirrored label."""
    rel = one_sided.copy()
    n = len(rel)
    for i in range(n):
        for j in range(n):
            if i != j and rel[i, j] == NONE:
                rel[i, j] = mirror_relation(one_sided[j, i])
    return rel


# nodes 5 and 2 list each other; 2 lists child 9, 9 does not list father 2; 4 lists father 9,
# 9 does not list child 4.
HAND = [("box", 5, [], [2]), ("apple", 2, [5], [9]), ("pen", 9, [], []), ("cup", 4, [9], [])]


def test_hand_written_xml(tmp_path):
    root = write_scenes(tmp_path / "v", {"h": HAND})
    one = VMRDReader(root, relation_labels="one_sided").read_record("h").relations
    P, C, N = PARENT, CHILD, NONE
    np.testing.assert_array_equal(one, [[N, P, N, N],
                                        [C, N, P, N],
                                        [N, N, N, N],
                                        [N, N, C, N]])
    both = VMRDReader(root).read_record("h").relations
    np.testing.assert_array_equal(both, [[N, P, N, N],
                                         [C, N, P, N],
                                         [N, C, N, P],
                                         [N, N, C, N]])
    with pytest.raises(ValueError, match="relation_labels: expected one of"):
        VMRDReader(root, relation_labels="one-sided")


def _random_scene(rng):
    """Objects stacked in a random order; each pair related with probability 0.5, written on
    the parent's side, the child's side or both."""
    n = int(rng.integers(2, 7))
    nodes = [int(v) for v in rng.choice(40, n, replace=False)]
    rank = rng.permutation(n)
    fathers, children = [[] for _ in range(n)], [[] for _ in range(n)]
    for a in range(n):
        for b in range(n):
            if rank[a] < rank[b] and rng.random() < 0.5:      # a is b's parent
                side = rng.integers(3)
                if side in (0, 2):
                    children[a].append(nodes[b])
                if side in (1, 2):
                    fathers[b].append(nodes[a])
    return [(NAMES[k], nodes[k], fathers[k], children[k]) for k in range(n)]


def test_random_relation_sets_against_their_loader(tmp_path):
    rng = np.random.default_rng(42)
    scenes = {f"s{k}": _random_scene(rng) for k in range(40)}
    root = write_scenes(tmp_path / "v", scenes)
    one = {r.image_id: r.relations for r in
           VMRDReader(root, relation_labels="one_sided").read_split("trainval")}
    both = {r.image_id: r.relations for r in VMRDReader(root).read_split("trainval")}
    differ = 0
    for image_id, objects in scenes.items():
        want = their_loader(objects)
        np.testing.assert_array_equal(one[image_id], want, err_msg=image_id)
        np.testing.assert_array_equal(both[image_id], mirrored(want), err_msg=image_id)
        differ += int(not np.array_equal(want, mirrored(want)))
    assert differ >= 10         # the two readings differ on many of the scenes


def test_the_option_reaches_the_training_records(tmp_path):
    root = write_scenes(tmp_path / "v", {"h": HAND})
    c = get_config("vmrd")
    c.data.root = str(root)
    assert c.data.relation_labels == "mirrored"
    np.testing.assert_array_equal(load_records(c, "trainval")[0].relations,
                                  VMRDReader(root).read_record("h").relations)
    c.data.relation_labels = "one_sided"
    np.testing.assert_array_equal(load_records(c, "trainval")[0].relations,
                                  their_loader(HAND))
    assert get_config("vmrd_authors").data.relation_labels == "one_sided"
    assert get_config("synthetic").data.relation_labels == "mirrored"
