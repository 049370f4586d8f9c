"""Image formats: openpi's resize_with_pad (checked against a PIL reference of its semantics) and
the openpi orientation of our upright renders."""

import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from envs_mjx.images import openpi_image, resize_with_pad


def pil_resize_with_pad(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """openpi's `image_tools.resize_with_pad` for uint8 images, written out with PIL."""
    pil = Image.fromarray(img)
    cw, ch = pil.size
    ratio = max(cw / width, ch / height)
    rh, rw = int(ch / ratio), int(cw / ratio)
    resized = pil.resize((rw, rh), resample=Image.BILINEAR)
    out = Image.new(resized.mode, (width, height), 0)
    out.paste(resized, ((width - rw) // 2, (height - rh) // 2))
    return np.asarray(out)


@pytest.mark.parametrize("shape", [(256, 256, 3), (200, 300, 3), (300, 200, 3), (224, 224, 3)])
def test_resize_with_pad_matches_openpi_within_one_level(shape):
    img = np.random.default_rng(0).integers(0, 256, shape).astype(np.uint8)
    ours = np.asarray(resize_with_pad(jnp.asarray(img), 224, 224))
    ref = pil_resize_with_pad(img, 224, 224)
    assert ours.shape == ref.shape == (224, 224, 3) and ours.dtype == np.uint8
    diff = np.abs(ours.astype(int) - ref.astype(int))
    assert diff.max() <= 1 and diff.mean() < 0.3
    if shape[0] != shape[1]:  # padding rows / columns are exactly zero where openpi's are
        np.testing.assert_array_equal(ours[ref.sum(axis=(1, 2)) == 0], 0)


def test_openpi_image_is_the_mirrored_upright_view():
    img = np.zeros((2, 256, 256, 3), np.uint8)
    img[:, 10:40, 10:40] = 255  # top-left marker in the upright render
    out = np.asarray(openpi_image(jnp.asarray(img)))
    assert out.shape == (2, 224, 224, 3)
    # robosuite frames are bottom-up; openpi rotates them 180 degrees: top stays top, left -> right.
    assert out[:, 20, 224 - 20].min() == 255 and out[:, 20, 20].max() == 0
