"""The verifier's visual featurizer: parameter-free spatial statistics of one RGB view.

Per view, 54 features, in this order (`[0, 1]` scale, i.e. uint8 / 255):

    [0:48]   3x4x4 adaptive average pool, channel-major: index c * 16 + 4 * i + j is channel c
             (R, G, B), row bin i (top to bottom), column bin j (left to right) -- the order of
             torch's `AdaptiveAvgPool2d(4)(x).flatten(1)` on a (3, H, W) image
    [48:51]  per-channel mean (R, G, B)
    [51:54]  per-channel standard deviation over the H x W pixels (population, ddof 0)

Bins follow `AdaptiveAvgPool2d`: row bin i spans floor(i * H / 4) .. ceil((i + 1) * H / 4)
(exclusive end), so bins overlap when H is not a multiple of 4; at 112 px they are 28 px apart.

    featurize(images)   # (..., H, W, 3) uint8 -> (..., 54) float32, any leading dims, jittable
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

GRID = 4  # pooled bins per side
NUM_FEATURES = 3 * GRID * GRID + 3 + 3  # pool + mean + std per view = 54
SLICES = {"pool": slice(0, 48), "mean": slice(48, 51), "std": slice(51, 54)}


def pool_matrix(size: int, bins: int = GRID) -> np.ndarray:
    """(bins, size) averaging weights of adaptive average pooling along one axis."""
    if size < bins:
        raise ValueError(f"an image side of {size} px is smaller than the {bins} pooling bins")
    m = np.zeros((bins, size), np.float32)
    for i in range(bins):
        lo, hi = (i * size) // bins, -((-(i + 1) * size) // bins)  # floor, ceil
        m[i, lo:hi] = 1.0 / (hi - lo)
    return m


@jax.jit
def featurize(images: jax.Array) -> jax.Array:
    """(..., H, W, 3) uint8 RGB -> (..., 54) float32 (layout in the module docstring)."""
    if images.ndim < 3 or images.shape[-1] != 3:
        raise ValueError(f"images have shape {images.shape}; expected (..., H, W, 3) RGB")
    h, w = images.shape[-3:-1]
    x = images.astype(jnp.float32) / 255.0
    pooled = jnp.einsum("ih,...hwc,jw->...cij", pool_matrix(h), x, pool_matrix(w))
    lead = images.shape[:-3]
    mean = x.mean(axis=(-3, -2))
    std = x.std(axis=(-3, -2))
    return jnp.concatenate([pooled.reshape(*lead, 3 * GRID * GRID), mean, std], axis=-1)
