"""corrector.features against a loop-by-loop NumPy reference of torch's AdaptiveAvgPool2d + stats."""

import math

import numpy as np
import pytest

from corrector.features import NUM_FEATURES, SLICES, featurize


def reference(img: np.ndarray) -> np.ndarray:
    """One (H, W, 3) uint8 image -> (54,), written the slow, obvious way."""
    x = img.astype(np.float64) / 255.0
    h, w, _ = x.shape
    pool = []
    for c in range(3):
        for i in range(4):
            r0, r1 = math.floor(i * h / 4), math.ceil((i + 1) * h / 4)
            for j in range(4):
                c0, c1 = math.floor(j * w / 4), math.ceil((j + 1) * w / 4)
                pool.append(x[r0:r1, c0:c1, c].mean())
    mean = [x[:, :, c].mean() for c in range(3)]
    std = [np.sqrt(((x[:, :, c] - x[:, :, c].mean()) ** 2).mean()) for c in range(3)]
    return np.array(pool + mean + std)


@pytest.mark.parametrize("shape", [(2, 3, 112, 112, 3), (4, 13, 10, 3)])
def test_featurize_equals_numpy_reference(shape):
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 256, shape, dtype=np.uint8)
    got = np.asarray(featurize(imgs))
    assert got.shape == shape[:-3] + (NUM_FEATURES,) and got.dtype == np.float32
    flat = imgs.reshape(-1, *shape[-3:])
    want = np.stack([reference(im) for im in flat]).reshape(got.shape)
    np.testing.assert_allclose(got, want, atol=2e-6)


def test_layout_is_channel_row_column():
    img = np.zeros((112, 112, 3), np.uint8)
    img[28:56, 84:112, 1] = 255  # green, row bin 1, column bin 3
    f = np.asarray(featurize(img))
    hot = np.zeros(48)
    hot[1 * 16 + 1 * 4 + 3] = 1.0
    np.testing.assert_allclose(f[SLICES["pool"]], hot, atol=1e-6)
    np.testing.assert_allclose(f[SLICES["mean"]], [0, 1 / 16, 0], atol=1e-6)
    np.testing.assert_allclose(f[SLICES["std"]], [0, np.sqrt(1 / 16 - 1 / 256), 0], atol=1e-6)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="expected"):
        featurize(np.zeros((112, 112), np.uint8))
    with pytest.raises(ValueError, match="smaller than"):
        featurize(np.zeros((3, 3, 3), np.uint8))
