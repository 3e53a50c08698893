"""The network's output for one image, as plain NumPy arrays: what the robot side consumes.

Frames and conventions (defined elsewhere, used here):

* boxes: ``(x1, y1, x2, y2)`` in continuous, 0-based pixels of the **original** image, x right,
  y down (:mod:`mtgrasp_jax.geometry.boxes`);
* grasps: ``(cx, cy, w, h, theta)`` in pixels of the original image, theta in degrees, ``w`` the
  opening width along direction theta (:mod:`mtgrasp_jax.geometry.grasps`);
* relations: ids of :mod:`mtgrasp_jax.labels` for ordered pairs ``(i, j)``:
  ``relation_probs[i, j, PARENT]`` = P(i is the parent of j) = P(j lies on i, i.e. i is under j);
  ``relation_probs[i, j, CHILD]`` = P(i lies on j); ``relation_probs[i, j, NONE]`` = P(no
  relation). The diagonal is ignored.

NumPy only (no JAX): this module is part of the robot runtime.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from mtgrasp_jax.labels import NUM_RELATIONS, VMRD_CLASSES


class PaddedOutputs(NamedTuple):
    """The network's fixed-shape (padded) outputs of one image, M slots (any array type NumPy
    can convert, e.g. a jax.Array, without importing JAX): boxes (M, 4), classes (M,),
    scores (M,), valid (M,) bool, grasps (M, K, 5), grasp_scores (M, K), relation_probs
    (M, M, 3), grasp_valid (M, K) or None. :meth:`Detections.from_padded` reads them."""

    boxes: Any
    classes: Any
    scores: Any
    valid: Any
    grasps: Any
    grasp_scores: Any
    relation_probs: Any
    grasp_valid: Any = None


@dataclass
class Detections:
    """Detections of one image with their grasp candidates and pairwise relation probabilities.

    Attributes:
      boxes: (N, 4) float, x1y1x2y2 in original-image pixels.
      classes: (N,) int class ids (indices into ``class_names``; 0 is background).
      scores: (N,) float detection scores.
      grasps: (N, K, 5) float grasp candidates per detection, ``(cx, cy, w, h, theta_deg)`` in
        original-image pixels, normally sorted by score, highest first (not relied upon).
      grasp_scores: (N, K) float scores of the candidates.
      relation_probs: (N, N, 3) float relation probabilities of ordered pairs (module docstring).
      class_names: the class list that ``classes`` indexes (default: VMRD's).
      grasp_valid: (N, K) bool, False for padding candidates (default: all True). A
        detection may have no valid candidate at all (e.g. ground truth of an object without a
        grasp): :meth:`has_grasp` is False for it, and it has no grasp to draw or execute.
      image_size: ``(H, W)`` of the original image the pixels refer to, when known (None:
        unknown); ``plan_robot_grasp`` checks the depth image against it.
    """

    boxes: np.ndarray
    classes: np.ndarray
    scores: np.ndarray
    grasps: np.ndarray
    grasp_scores: np.ndarray
    relation_probs: np.ndarray
    class_names: tuple[str, ...] = VMRD_CLASSES
    grasp_valid: np.ndarray | None = field(default=None)
    image_size: tuple[int, int] | None = None

    def __post_init__(self):
        if self.image_size is not None:
            size = tuple(np.asarray(self.image_size).reshape(-1).tolist())
            if len(size) != 2 or not all(float(v).is_integer() and v > 0 for v in size):
                raise ValueError(f"image_size must be (H, W), two positive integers, "
                                 f"got {self.image_size!r}")
            self.image_size = (int(size[0]), int(size[1]))
        self.boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 4)
        n = self.boxes.shape[0]
        self.classes = np.asarray(self.classes, dtype=np.int64).reshape(n)
        self.scores = np.asarray(self.scores, dtype=np.float64).reshape(n)
        self.grasps = np.asarray(self.grasps, dtype=np.float64)
        if self.grasps.ndim != 3 or self.grasps.shape[0] != n or self.grasps.shape[2] != 5:
            raise ValueError(f"grasps must be (N={n}, K, 5), got {self.grasps.shape}")
        k = self.grasps.shape[1]
        self.grasp_scores = np.asarray(self.grasp_scores, dtype=np.float64)
        if self.grasp_scores.shape != (n, k):
            raise ValueError(f"grasp_scores must be ({n}, {k}), got {self.grasp_scores.shape}")
        self.relation_probs = np.asarray(self.relation_probs, dtype=np.float64)
        if n == 0 and self.relation_probs.size == 0:
            self.relation_probs = self.relation_probs.reshape(0, 0, NUM_RELATIONS)
        if self.relation_probs.shape != (n, n, NUM_RELATIONS):
            raise ValueError(
                f"relation_probs must be ({n}, {n}, {NUM_RELATIONS}), "
                f"got {self.relation_probs.shape}")
        if self.grasp_valid is None:
            self.grasp_valid = np.ones((n, k), dtype=bool)
        else:
            self.grasp_valid = np.asarray(self.grasp_valid, dtype=bool)
            if self.grasp_valid.shape != (n, k):
                raise ValueError(f"grasp_valid must be ({n}, {k}), got {self.grasp_valid.shape}")
        self.class_names = tuple(self.class_names)
        if n and (self.classes.min() < 0 or self.classes.max() >= len(self.class_names)):
            raise ValueError("class ids out of range of class_names")

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def has_grasp(self) -> np.ndarray:
        """(N,) bool: whether each detection has a candidate that grasp selection may choose
        (``grasp_valid``, a finite score and five finite numbers:
        :func:`~mtgrasp_jax.runtime.grasp_selection.usable_candidates`)."""
        from mtgrasp_jax.runtime.grasp_selection import usable_candidates

        return usable_candidates(self.grasps, self.grasp_scores, self.grasp_valid).any(axis=1)

    def class_name(self, i: int) -> str:
        """The class name of detection ``i``."""
        return self.class_names[int(self.classes[i])]

    def label(self, i: int) -> str:
        """A short human-readable label of detection ``i``, e.g. ``'2 cup (0.93)'``."""
        return f"{i} {self.class_name(i)} ({self.scores[i]:.2f})"

    def subset(self, index) -> Detections:
        """The detections at ``index`` (int array or bool mask), relations restricted to them."""
        idx = np.arange(len(self))[np.asarray(index)]
        return Detections(
            boxes=self.boxes[idx], classes=self.classes[idx], scores=self.scores[idx],
            grasps=self.grasps[idx], grasp_scores=self.grasp_scores[idx],
            relation_probs=self.relation_probs[np.ix_(idx, idx)],
            class_names=self.class_names, grasp_valid=self.grasp_valid[idx],
            image_size=self.image_size)

    @classmethod
    def from_padded(cls, padded: PaddedOutputs, class_names=VMRD_CLASSES, score_threshold=0.0,
                    image_scale=1.0, image_size=None) -> Detections:
        """Build from fixed-shape (padded) network outputs of one image.

        Args:
          padded: :class:`PaddedOutputs`, the padded arrays.
          class_names: the names of the class ids.
          score_threshold: keep slots with ``valid & (score > score_threshold)``
            (relations are used for detections with score > 0.5, docs/metrics.md).
          image_scale: the factor by which the network's input was scaled from the original image
            (network pixels = original pixels * image_scale); box and grasp coordinates and grasp
            sizes are divided by it (the resize is isotropic, so theta is unchanged).
          image_size: ``(H, W)`` of the original image, when known.
        """
        p = padded
        scores = np.asarray(p.scores, dtype=np.float64)
        idx = np.flatnonzero(np.asarray(p.valid, dtype=bool) & (scores > score_threshold))
        s = float(image_scale)
        g = np.asarray(p.grasps, dtype=np.float64)[idx].copy()
        g[..., :4] /= s
        return cls(
            boxes=np.asarray(p.boxes, dtype=np.float64)[idx] / s,
            classes=np.asarray(p.classes)[idx], scores=scores[idx], grasps=g,
            grasp_scores=np.asarray(p.grasp_scores)[idx],
            relation_probs=np.asarray(p.relation_probs)[np.ix_(idx, idx)],
            class_names=class_names,
            grasp_valid=None if p.grasp_valid is None else np.asarray(p.grasp_valid)[idx],
            image_size=image_size)
