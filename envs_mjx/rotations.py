"""Rotation conversions in JAX (and NumPy where the scene is built). Quaternions are wxyz (MuJoCo's
order) unless a name says xyzw."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def quat_to_mat_np(q: np.ndarray) -> np.ndarray:
    """(4,) wxyz -> (3, 3), NumPy."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_quat_np(yaw: float) -> np.ndarray:
    """(4,) wxyz of a rotation by `yaw` rad about world z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def quat_to_mat(q: jnp.ndarray) -> jnp.ndarray:
    """(..., 4) wxyz -> (..., 3, 3)."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        jnp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        jnp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ]
    return jnp.stack(rows, -2)


def mat_to_quat(r: jnp.ndarray) -> jnp.ndarray:
    """(..., 3, 3) -> (..., 4) wxyz with w >= 0 (robosuite's `mat2quat` sign convention).

    Branch-free: computes all four Shepperd candidates and keeps the best conditioned one.
    """
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    cands = jnp.stack(
        [
            jnp.stack(
                [
                    1 + m00 + m11 + m22,
                    r[..., 2, 1] - r[..., 1, 2],
                    r[..., 0, 2] - r[..., 2, 0],
                    r[..., 1, 0] - r[..., 0, 1],
                ],
                -1,
            ),
            jnp.stack(
                [
                    r[..., 2, 1] - r[..., 1, 2],
                    1 + m00 - m11 - m22,
                    r[..., 0, 1] + r[..., 1, 0],
                    r[..., 0, 2] + r[..., 2, 0],
                ],
                -1,
            ),
            jnp.stack(
                [
                    r[..., 0, 2] - r[..., 2, 0],
                    r[..., 0, 1] + r[..., 1, 0],
                    1 - m00 + m11 - m22,
                    r[..., 1, 2] + r[..., 2, 1],
                ],
                -1,
            ),
            jnp.stack(
                [
                    r[..., 1, 0] - r[..., 0, 1],
                    r[..., 0, 2] + r[..., 2, 0],
                    r[..., 1, 2] + r[..., 2, 1],
                    1 - m00 - m11 + m22,
                ],
                -1,
            ),
        ],
        -2,
    )  # (..., 4 candidates, 4)
    diag = jnp.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = jnp.argmax(diag, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_to_axisangle(q: jnp.ndarray) -> jnp.ndarray:
    """(..., 4) wxyz -> (..., 3) axis * angle, exactly openpi's LIBERO `_quat2axisangle`
    (which takes xyzw): zero vector when the rotation is the identity."""
    w = jnp.clip(q[..., 0], -1.0, 1.0)
    den = jnp.sqrt(jnp.maximum(1.0 - w * w, 0.0))
    safe = den > 1e-6
    scale = jnp.where(safe, 2.0 * jnp.arccos(w) / jnp.where(safe, den, 1.0), 0.0)
    return q[..., 1:] * scale[..., None]


def axisangle_to_mat(v: jnp.ndarray) -> jnp.ndarray:
    """(..., 3) axis * angle [rad] -> (..., 3, 3) by Rodrigues' formula."""
    angle = jnp.linalg.norm(v, axis=-1, keepdims=True)
    axis = v / jnp.maximum(angle, 1e-9)
    half = angle / 2
    q = jnp.concatenate([jnp.cos(half), axis * jnp.sin(half)], -1)
    return quat_to_mat(q)


def rot_error(r_goal: jnp.ndarray, r: jnp.ndarray) -> jnp.ndarray:
    """World-frame axis-angle (3,) [rad] of the rotation taking `r` to `r_goal`."""
    return quat_to_axisangle(mat_to_quat(r_goal @ r.T))


def quat_yaw(q: jnp.ndarray) -> jnp.ndarray:
    """(..., 4) wxyz -> (...,) rotation about world z [rad] (the z-y-x Euler yaw)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
