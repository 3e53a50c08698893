"""Built-in synthetic table-top stacking scenes, written to disk in the VMRD layout.

The scenes are a stand-in for VMRD that needs no download (docs/data.md): a seeded,
deterministic generator draws 2-5 (up to 9) flat coloured shapes on a textured table, many of
them overlapping, and writes

```
<root>/Annotations/<id>.xml        VOC: <name>, <bndbox> (1-based), <index>, <father>, <children>
<root>/JPEGImages/<id>.jpg
<root>/Grasps/<id>.txt             x1 y1 x2 y2 x3 y3 x4 y4 node_id class_name
<root>/Masks/<id>.png              16-bit PNG: bit k set where the k-th <object> of the XML lies
<root>/ImageSets/Main/trainval.txt and test.txt
<root>/manifest.json               the generator parameters (reuse / regenerate decision)
```

through ``data/vmrd_writer.py`` (its conventions), which ``data/vmrd.py`` reads back exactly
like real VMRD. ``Masks/`` is the one extra (real VMRD has no masks): each object's full pixel
mask, occluded parts included. Nothing in the package reads it; it is written so that the
files of generator version 2 stay as they are. The class names are ``labels.SYNTHETIC_CLASSES``.

The generator is three modules: ``synthetic_shapes`` (shapes, grasps fitted to the masks, the
layout), ``synthetic_render`` (the picture) and this one (one scene, its files, the dataset).

Ground truth, by construction (the constants are ``synthetic_shapes``'):

* **Stacking.** Objects are drawn in order; an object drawn later lies on top of every earlier
  object whose (full) mask it overlaps. So object ``i`` is the PARENT of object ``k`` when
  ``i`` was drawn before ``k`` and their pixel masks overlap (mask overlap, not box overlap).
  Placements that would create an ambiguous sliver of overlap (a few pixels) are rejected, so
  every pair either clearly overlaps or does not touch. The relation graph is acyclic (edges go
  from earlier to later objects). Both ``<father>`` and ``<children>`` are written.
* **Boxes** are the full (amodal) extent of each object's mask, occluded parts included, as
  VMRD's annotators box whole objects; 0-based continuous ``(x1, y1, x2, y2)`` =
  ``(min col, min row, max col + 1, max row + 1)``, written 1-based (+1) in the XML.
  An object must keep at least ``MIN_VISIBLE_FRACTION`` of its mask visible.
* **Grasps** are rectangles across the object's narrow dimension (the opening edge p1 -> p2
  spans the object plus a margin, the jaws p2 -> p3 and p4 -> p1 lie just outside it), generated
  from per-shape candidate centres and angles, fitted to the object's mask, and kept only if
  the jaws do not land on the object itself, the rectangle lies inside the image and at most
  ``MAX_GRASP_COVER`` of it is covered by objects on top. Each object keeps at least
  ``MIN_GRASPS``; a placement that would leave an earlier object with fewer is rejected.
* **Node ids** (``<index>``) are distinct random integers, and objects appear in the XML in a
  shuffled order, so the reader's node-id handling is exercised.

Determinism: image ``i`` of split ``s`` is generated from ``SeedSequence([seed, s, i])`` alone,
so the files do not depend on the number of worker processes.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from mtgrasp_jax.atomic import atomic_path
from mtgrasp_jax.data.synthetic_render import render
from mtgrasp_jax.data.synthetic_shapes import layout
from mtgrasp_jax.data.vmrd_writer import SceneAnnotation, make_layout, write_scene, write_split
from mtgrasp_jax.labels import SYNTHETIC_CLASSES

GENERATOR = "mtgrasp_jax.data.synthetic"   # the manifest's "generator"
GENERATOR_VERSION = 2          # 2: Masks/ (the images and labels are those of version 1)
MANIFEST = "manifest.json"
_SPLITS = (("trainval", 0), ("test", 1))


# ----------------------------------------------------------------------------------------------
# One image -> files.


def generate_scene(seed_seq, image_size, min_objects, max_objects):
    """One scene in memory: (image (H, W, 3) uint8 RGB, objects, relations (N, N), node_ids)."""
    rng = np.random.default_rng(seed_seq)
    h, w = image_size
    s = min(h, w) / 320.0
    for _ in range(50):
        n = int(rng.integers(min_objects, max_objects + 1))
        objs, rel = layout(rng, h, w, n, s)
        if len(objs) >= min_objects:
            break
    else:
        raise RuntimeError(f"could not place {min_objects} objects on a {h}x{w} image")
    n = len(objs)
    node_ids = [int(v) for v in rng.choice(np.arange(1, 3 * n + 3), size=n, replace=False)]
    image = render(rng, h, w, s, objs)
    return image, objs, rel, node_ids


def _write_one(args):
    root, image_id, seed, split_code, index, image_size, min_objects, max_objects = args
    ss = np.random.SeedSequence([seed, split_code, index])
    image, objs, rel, node_ids = generate_scene(ss, image_size, min_objects, max_objects)
    rng = np.random.default_rng(ss.spawn(1)[0])
    order = rng.permutation(len(objs))
    root = Path(root)
    scene = SceneAnnotation(names=[o.cls for o in objs], boxes=np.array([o.bbox for o in objs]),
                            node_ids=node_ids, relations=rel, grasps=[o.grasps for o in objs],
                            order=order)
    write_scene(root, image_id, image, scene, folder="synthetic")
    write_object_masks(root / "Masks" / f"{image_id}.png", [objs[i].mask for i in order])
    return len(objs)


def write_object_masks(path, masks) -> None:
    """Write full object masks as one 16-bit PNG: bit k of a pixel is set where ``masks[k]``
    ((H, W) bool, in the order of the XML's objects) is; at most 16 objects."""
    if len(masks) > 16:
        raise ValueError(f"{path}: {len(masks)} objects; a 16-bit mask file holds at most 16")
    packed = np.zeros(masks[0].shape, np.uint16)
    for k, m in enumerate(masks):
        packed |= (np.asarray(m, bool).astype(np.uint16) << np.uint16(k))
    if not cv2.imwrite(str(path), packed):
        raise OSError(f"could not write {path}")


# ----------------------------------------------------------------------------------------------
# The dataset on disk.


def _params(num_train, num_test, image_size, min_objects, max_objects, seed):
    return {
        "generator": GENERATOR,
        "version": GENERATOR_VERSION,
        "num_train": int(num_train),
        "num_test": int(num_test),
        "image_size": [int(image_size[0]), int(image_size[1])],
        "min_objects": int(min_objects),
        "max_objects": int(max_objects),
        "seed": int(seed),
        "classes": list(SYNTHETIC_CLASSES),
    }


def read_manifest(root) -> dict | None:
    """The generator parameters stored in ``root``, or None if there are none."""
    p = Path(root) / MANIFEST
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def is_synthetic_root(root) -> bool:
    """Whether ``root`` holds scenes of this generator (its ``manifest.json``)."""
    m = read_manifest(root)
    return isinstance(m, dict) and m.get("generator") == GENERATOR


def ensure_dataset(root, num_train=3000, num_test=300, image_size=(320, 320), min_objects=2,
                   max_objects=5, seed=0, workers=None) -> Path:
    """Generate the synthetic dataset into ``root`` unless it is already there.

    Args:
      root: target directory (VMRD layout, see the module docstring).
      num_train, num_test: images in ``trainval`` and ``test``.
      image_size: ``(H, W)`` pixels; object sizes scale with ``min(H, W) / 320`` (about
        50-150 px on a 320 px image, so detectable at stride 16).
      min_objects, max_objects: objects per image, drawn uniformly (max at most 9); the
        generator may place fewer than drawn (never fewer than ``min_objects``) when the table
        is full.
      seed: the dataset seed; image ``i`` of a split depends only on ``(seed, split, i)``.
      workers: processes (None: all CPUs, 1 for small sets; 1: in this process).
    Returns:
      ``Path(root)``.

    A ``manifest.json`` with the parameters marks a finished dataset: a second call with the
    same parameters returns at once; different parameters regenerate it (only if ``root`` holds
    a manifest written by this generator; any other non-empty ``root`` is an error). Generation
    goes to a temporary sibling directory which replaces ``root`` at the end
    (``atomic.atomic_path``), so ``root`` is never half-written. Progress goes to stderr.
    """
    if not 1 <= min_objects <= max_objects <= 9:
        raise ValueError(f"need 1 <= min_objects <= max_objects <= 9, got "
                         f"{min_objects}, {max_objects}")
    root = Path(root)
    params = _params(num_train, num_test, image_size, min_objects, max_objects, seed)
    old = read_manifest(root)
    if old == params:
        return root
    if root.exists() and any(root.iterdir()):
        if old is None or old.get("generator") != params["generator"]:
            raise FileExistsError(
                f"{root}: exists and is not a synthetic dataset written by this generator "
                f"(no {MANIFEST}); refusing to overwrite it")
        print(f"synthetic: parameters changed, regenerating {root}", file=sys.stderr)
    t0 = time.time()
    try:
        with atomic_path(root, directory=True) as tmp:  # replaces root whole at the end
            os.chmod(tmp, 0o755)  # mkdtemp makes 0700 directories
            _generate(tmp, root, params, workers)
            if read_manifest(root) == params:  # someone else finished first: keep theirs
                raise _FinishedElsewhere
    except _FinishedElsewhere:
        return root
    print(f"synthetic: done in {time.time() - t0:.1f} s", file=sys.stderr)
    return root


class _FinishedElsewhere(Exception):
    """Another process wrote the same dataset while this one generated it."""


def _generate(tmp: Path, root: Path, params: dict, workers) -> None:
    """Write the whole dataset of ``params`` into the empty folder ``tmp`` (that becomes
    ``root``). Plain writes: nothing is visible at ``root`` until ``tmp`` replaces it."""
    num_train, num_test = params["num_train"], params["num_test"]
    image_size = tuple(params["image_size"])
    make_layout(tmp, extra=("Masks",))
    jobs, split_ids = [], {}
    start = 0
    for (split, code), count in zip(_SPLITS, (num_train, num_test), strict=True):
        ids = [f"{start + i:06d}" for i in range(count)]
        split_ids[split] = ids
        jobs += [(str(tmp), image_id, params["seed"], code, i, image_size,
                  params["min_objects"], params["max_objects"]) for i, image_id in enumerate(ids)]
        start += count
    total = len(jobs)
    if workers is None:
        workers = 1 if total < 64 else min(os.cpu_count() or 1, 8)
    t0 = time.time()
    print(f"synthetic: generating {total} images {image_size[0]}x{image_size[1]} into "
          f"{root} ({workers} worker(s))", file=sys.stderr)
    step = max(total // 10, 50)

    def progress(done):
        if done % step == 0 or done == total:
            el = time.time() - t0
            print(f"synthetic: {done}/{total} images, {el:.1f} s", file=sys.stderr)

    if workers <= 1:
        for k, job in enumerate(jobs, 1):
            _write_one(job)
            progress(k)
    else:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=ctx) as ex:
            for k, _ in enumerate(ex.map(_write_one, jobs, chunksize=16), 1):
                progress(k)
    for split, ids in split_ids.items():
        write_split(tmp, split, ids)
    (tmp / MANIFEST).write_text(json.dumps(params, indent=1) + "\n")
