"""RoI pooling of C4 features, as a stage's plain-valued setting.

A :class:`RoIPooler` is fixed when the network is built (``from_config``); calling it pools
canvas-pixel boxes (B, N, 4) x1y1x2y2 from features (B, h, w, C) at stride 16 into
(B * N, g, g, C), image-major.
"""

from __future__ import annotations

from typing import NamedTuple

from mtgrasp_jax.layers.resnet import FEATURE_STRIDE
from mtgrasp_jax.ops.roi_align import roi_align_per_image
from mtgrasp_jax.ops.roi_align_avg import roi_align_avg_per_image
from mtgrasp_jax.ops.roi_pool import roi_pool_per_image

POOLERS = ("align", "align_avg", "pool")


class RoIPooler(NamedTuple):
    """mode: "align" (torchvision's RoIAlign with ``sampling_ratio`` and ``aligned``),
    "align_avg" (the authors' RoIAlignAvg, ``ops/roi_align_avg.py``) or "pool" (caffe's
    RoIPool, ``ops/roi_pool.py``); size: the output grid g."""

    mode: str
    size: int
    sampling_ratio: int = 0
    aligned: bool = True

    @classmethod
    def for_objects(cls, model_cfg) -> RoIPooler:
        """The object pooling of a ``model`` config (``roi.pool_mode``)."""
        r = model_cfg.roi
        return cls(str(r.pool_mode), int(r.pool_size), int(r.sampling_ratio), bool(r.aligned))

    @classmethod
    def for_relations(cls, model_cfg) -> RoIPooler:
        """The relation branches' pooling: the object pooling (``relation.pool_mode = "roi"``)
        or caffe's RoIPool ("pool") at ``roi.pool_size``."""
        if model_cfg.relation.pool_mode != "pool":
            return cls.for_objects(model_cfg)
        return cls("pool", int(model_cfg.roi.pool_size))

    def __call__(self, features, boxes):
        """features (B, h, w, C), boxes (B, N, 4) canvas pixels -> (B * N, g, g, C)."""
        b, n = boxes.shape[:2]
        scale = 1.0 / FEATURE_STRIDE
        if self.mode == "align_avg":
            pooled = roi_align_avg_per_image(features, boxes, output_size=self.size,
                                             spatial_scale=scale)
        elif self.mode == "pool":
            pooled = roi_pool_per_image(features, boxes, output_size=self.size,
                                        spatial_scale=scale)
        else:
            pooled = roi_align_per_image(features, boxes, output_size=self.size,
                                         spatial_scale=scale,
                                         sampling_ratio=self.sampling_ratio,
                                         aligned=self.aligned)
        return pooled.reshape((b * n,) + pooled.shape[2:])
