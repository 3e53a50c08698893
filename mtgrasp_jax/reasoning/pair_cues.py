"""The synthetic default's extra pair cues for the relation head (not in the paper).

OP2L's union branch sees the union box of (o1, o2) but not which object is which, nor which
one fills the overlap. Three cues, each turned on by ``configs/synthetic.py``
(``docs/experiments.md`` has the measurements):

* box masks (``relation.box_masks``, an "mlp" union branch): :func:`union_masks`, each box's
  exact coverage of the union RoI's g x g bins, appended to the union's pooled C4 features;
* the pixel branch (``relation.pixel_size > 0``): :class:`PairPixelBranch` on the union box's
  RGB pixels (:func:`union_pixels`) with the two boxes' masks;
* region statistics (``relation.region_stats``): :class:`RegionStatsBranch`, the same
  comparison of regions on the union RoI's pooled C4 features.

Boxes are x1y1x2y2 canvas pixels; P is the number of ordered pairs.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mtgrasp_jax.geometry import boxes as box_ops
from mtgrasp_jax.layers.image import normalise_image
from mtgrasp_jax.ops.roi_align import roi_align_gather


def union_masks(boxes_1, boxes_2, union, g: int):
    """(B, P, 4) boxes of o1, o2 and their union -> (B*P, g, g, 2): each box's exact
    coverage of the union RoI's g x g bins (channel 0 o1, 1 o2; ``box_coverage_grid``), no
    gradient. Without them the union features of (i, j) and (j, i) are identical."""
    m = jnp.stack([box_ops.box_coverage_grid(boxes_1, union, g, xp=jnp),
                   box_ops.box_coverage_grid(boxes_2, union, g, xp=jnp)], axis=-1)
    return jax.lax.stop_gradient(m.reshape((-1, g, g, 2)))


def union_pixels(images, boxes_1, boxes_2, union, size: int, style: str):
    """The pixel branch's input: images (B, Hc, Wc, 3) RGB 0..255; boxes_1, boxes_2, union
    (B, P, 4) -> (B*P, size, size, 5): the normalised image (``normalise_image`` of ``style``,
    no gradient) RoIAligned over the union box (sampling ratio 2, aligned), then o1's and
    o2's coverage masks of the size x size grid as the last two channels."""
    b, p = union.shape[:2]
    x = normalise_image(jax.lax.stop_gradient(images), style, xp=jnp)
    # Gathering the samples' neighbours reads far fewer values than contracting every row and
    # column of the (Hc, Wc) image.
    crops = roi_align_gather(x, jax.lax.stop_gradient(union), output_size=size,
                             spatial_scale=1.0, sampling_ratio=2, aligned=True)
    masks = jnp.stack([box_ops.box_coverage_grid(boxes_1, union, size, xp=jnp),
                       box_ops.box_coverage_grid(boxes_2, union, size, xp=jnp)], axis=-1)
    x = jnp.concatenate([crops, jax.lax.stop_gradient(masks)], axis=-1)
    return x.reshape((b * p, size, size, x.shape[-1]))


def region_comparison(f, m1, m2):
    """The region statistics of ``PairPixelBranch`` and ``RegionStatsBranch``.

    f (P, s, s, E) an embedding of the union box; m1, m2 (P, s, s, 1) the coverage of o1 and
    o2. The means of f over the overlap (m1 * m2), o1 only (m1 * (1 - m2)) and o2 only
    (m2 * (1 - m1)): fi, f1, f2 -> (P, 7E) = [fi - f1, fi - f2, (fi - f1)^2, (fi - f2)^2,
    fi, f1, f2]. An empty region has mean 0.
    """
    def region_mean(v, w):
        return jnp.sum(v * w, axis=(1, 2)) / (jnp.sum(w, axis=(1, 2)) + 1e-3)

    regions = [m1 * m2, m1 * (1.0 - m2), m2 * (1.0 - m1)]
    fi, f1, f2 = (region_mean(f, w) for w in regions)
    return jnp.concatenate([fi - f1, fi - f2, (fi - f1) ** 2, (fi - f2) ** 2, fi, f1, f2], -1)


class PairPixelBranch(nn.Module):
    """Which of two boxes' contents fills their overlap: a region comparison on pixels.

    Input (P, s, s, 3 + 2) (:func:`union_pixels`). A fully convolutional embedding (3x3 convs
    of ``widths`` at stride 1 with ReLU, none if ``widths`` is empty, then a 1x1 conv to
    ``embed`` channels) is averaged over three regions (:func:`region_comparison`); the
    comparison goes through Dense + ReLU per ``dims`` -> (P, dims[-1]).

    The object on top is the one whose appearance fills the overlap; comparing region means is
    an inductive bias that generalises from a few thousand pairs, where a CNN with a flattening
    head (or the spatial mean of stride-16 features) memorises them (measured on the synthetic
    scenes: 73% vs 59% held-out direction accuracy from 6420 training pairs).
    """

    widths: Sequence[int] = (16, 32)
    embed: int = 32
    dims: Sequence[int] = (64,)

    @nn.compact
    def __call__(self, x):
        x = x.astype(jnp.float32)
        m1, m2 = x[..., -2:-1], x[..., -1:]
        he = nn.initializers.he_normal()
        f = x
        for i, w in enumerate(self.widths):
            f = nn.relu(nn.Conv(w, (3, 3), padding=1, kernel_init=he, name=f"conv{i}")(f))
        f = nn.Conv(self.embed, (1, 1), kernel_init=he, name="embed")(f)
        z = region_comparison(f, m1, m2)
        for i, h in enumerate(self.dims):
            z = nn.relu(nn.Dense(h, kernel_init=he, name=f"fc{i}")(z))
        return z


class RegionStatsBranch(nn.Module):
    """The same region comparison on the union RoI's pooled C4 features (not pixels).

    Input: pooled (P, g, g, C4) and the box masks (P, g, g, 2) (o1, o2; :func:`union_masks`)
    -> a 1x1 conv to ``embed`` channels, :func:`region_comparison`, Dense + ReLU per ``dims``
    -> (P, dims[-1]). It reuses the union RoI the relation head pools anyway, so it costs a few
    small matmuls per pair.
    """

    embed: int = 32
    dims: Sequence[int] = (64,)

    @nn.compact
    def __call__(self, pooled, masks):
        he = nn.initializers.he_normal()
        pooled = pooled.astype(jnp.float32)
        f = nn.Conv(self.embed, (1, 1), kernel_init=he, name="embed")(pooled)
        z = region_comparison(f, masks[..., 0:1], masks[..., 1:2])
        for i, h in enumerate(self.dims):
            z = nn.relu(nn.Dense(h, kernel_init=he, name=f"fc{i}")(z))
        return z
