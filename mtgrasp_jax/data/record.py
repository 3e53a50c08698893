"""The in-memory form of one annotated image, and the fixed-shape batch layout.

``SceneRecord`` is what the VMRD reader (``data/vmrd.py``) returns for every image, for real
VMRD and for the built-in synthetic scenes alike, in ORIGINAL image pixels:

* ``image_id``: str, the id from ``ImageSets/Main/<split>.txt``;
* ``image_path``: str, the JPEG; ``height``, ``width``: ints read from the image itself;
* ``boxes``: (N, 4) float32 x1y1x2y2, 0-based continuous (``geometry/boxes.py``);
* ``classes``: (N,) int32 class ids, 1..C (0 is background and never appears);
* ``node_ids``: (N,) int32 VMRD ``<index>`` of each object (NOT the file order);
* ``grasps``: (G, 5) float32 ``(cx, cy, w, h, theta)`` (``geometry/grasps.py``);
* ``grasp_owner``: (G,) int32 index into the N objects (not a node id);
* ``relations``: (N, N) int32, ``relations[i, j]`` is the label of the ordered pair
  (object i, object j) in ``labels`` ids (PARENT, CHILD, NONE), mirrored, diagonal NONE.

The image itself is loaded on demand (``load_image``), so a whole split's annotations fit in
memory cheaply.

Fixed-shape batch (what ``data/pipeline.py`` yields and the jitted step consumes); B images,
canvas ``(Hc, Wc)``, ``M = data.max_objects``, ``G = data.max_grasps``; coordinates are CANVAS
pixels (original pixels times ``scale``; the image sits in the top-left corner of the canvas):

* ``image``: (B, Hc, Wc, 3) float32 RGB in [0, 255], zero padding (normalisation is the model's);
* ``image_size``: (B, 2) int32 ``(h, w)`` of the resized image inside the canvas;
* ``scale``: (B,) float32 original -> canvas factor;
* ``boxes``: (B, M, 4) float32; ``classes``: (B, M) int32 (0 in padding);
  ``object_valid``: (B, M) bool;
* ``relations``: (B, M, M) int32 (NONE in padding); a pair (i, j) is valid when
  ``object_valid[i] & object_valid[j] & (i != j)``;
* ``grasps``: (B, G, 5) float32; ``grasp_owner``: (B, G) int32 object slot (0 in padding);
  ``grasp_valid``: (B, G) bool;
* ``index``: (B,) int32 position of the record in its split (to find the image id again).

Conventions (boxes, grasps, angle sign, relation labels, canvas): docs/conventions.md.
"""

from __future__ import annotations

import dataclasses

import numpy as np

BATCH_KEYS = (
    "image", "image_size", "scale", "boxes", "classes", "object_valid", "relations",
    "grasps", "grasp_owner", "grasp_valid", "index",
)


@dataclasses.dataclass(frozen=True)
class SceneRecord:
    image_id: str
    image_path: str
    height: int
    width: int
    boxes: np.ndarray
    classes: np.ndarray
    node_ids: np.ndarray
    grasps: np.ndarray
    grasp_owner: np.ndarray
    relations: np.ndarray

    @property
    def num_objects(self) -> int:
        return int(self.boxes.shape[0])

    def load_image(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB. Raises ``ValueError`` naming the file if it does not decode."""
        return read_rgb(self.image_path)


def read_rgb(path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file; ``ValueError`` naming the file if it does not
    decode, a truncated JPEG included (``jpeg.decode_rgb``)."""
    from mtgrasp_jax.data.jpeg import decode_rgb

    return decode_rgb(path)
