"""Camera images in the formats their consumers expect, batched and jittable.

Our renders are upright (row 0 at the top). robosuite's are vertically flipped (OpenGL's bottom-up
rows), and openpi's LIBERO client rotates them by 180 degrees before resizing, so what pi0 / pi0.5
were trained on is the upright view mirrored left-right. `openpi_image` reproduces that from an
upright render; `resize_with_pad` follows openpi's `image_tools.resize_with_pad` (aspect-preserving
bilinear resize, zero padding centred).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

POLICY_RENDER = 256  # px, the resolution LIBERO / openpi render at
POLICY_INPUT = 224  # px, what openpi's LIBERO client sends
VERIFIER_RES = 112  # px, the verifier's views (rendered directly at this size)


def resize_with_pad(images: jax.Array, height: int, width: int) -> jax.Array:
    """(..., H, W, 3) uint8 -> (..., height, width, 3) uint8: resize keeping the aspect ratio so the
    image fits, then pad with zeros to the target size, centred (openpi's semantics)."""
    h, w = images.shape[-3], images.shape[-2]
    ratio = max(w / width, h / height)
    rh, rw = int(h / ratio), int(w / ratio)
    lead = images.shape[:-3]
    x = images.astype(jnp.float32)
    if (rh, rw) != (h, w):
        # Bilinear with a filter widened by the downscale factor, as PIL's BILINEAR resize does.
        x = jax.image.resize(x, (*lead, rh, rw, images.shape[-1]), method="linear", antialias=True)
    x = jnp.clip(jnp.round(x), 0, 255).astype(jnp.uint8)
    top, left = (height - rh) // 2, (width - rw) // 2
    pad = [(0, 0)] * len(lead) + [(top, height - rh - top), (left, width - rw - left), (0, 0)]
    return jnp.pad(x, pad)


def openpi_image(upright: jax.Array) -> jax.Array:
    """(N, 256, 256, 3) uint8 upright render -> (N, 224, 224, 3) uint8 as openpi's LIBERO client
    builds `observation/image` / `observation/wrist_image` from robosuite's frames."""
    return resize_with_pad(upright[..., :, ::-1, :], POLICY_INPUT, POLICY_INPUT)
