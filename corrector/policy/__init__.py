"""Frozen-policy interface: what the rollout loop calls to get action chunks.

A policy maps one observation in openpi's LIBERO format

    {"observation/image": uint8 (224, 224, 3), "observation/wrist_image": uint8 (224, 224, 3),
     "observation/state": float32 (8,), "prompt": str}

to a reply dict whose "actions" is a chunk (H, 7): 6 end-effector deltas and the gripper command
(-1 open, +1 closed). Implementations: `noop.NoopPolicy` (in-process, registered as "noop"; see
`registry`) and `client.WebsocketPolicy` (any server speaking openpi's websocket protocol: ours in
`server`, or openpi's own `serve_policy.py`).

Batch error convention. `infer_batch(obs_list)` never raises for a failed request: it returns
(B, H, 7) float32 in which the rows of failed requests are all NaN, and `last_errors` maps each failed
row's index to the reason. Successful rows are validated finite (`validate_actions`), so a NaN row
means policy_error and nothing else. H is the shortest successful chunk (longer ones are cut to it),
or the implementation's fallback horizon when every row failed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

ACTION_DIM = 7  # LIBERO: 3 translation + 3 axis-angle rotation deltas, 1 gripper command


def bucket(n: int, least: int = 1) -> int:
    """Padded size for a batch of n rows: a power of two (at least `least`), so what runs on it
    compiles for a handful of sizes, not once per n (the loop's replans desynchronise, so a
    1500-world batch asks for hundreds of different sizes)."""
    return max(least, 1 << max(n - 1, 0).bit_length())


class PolicyError(RuntimeError):
    """A policy could not produce a valid action chunk (bad reply, server error, connection lost)."""


@runtime_checkable
class Policy(Protocol):
    metadata: dict
    """What the policy declares about itself; for a server, its metadata frame."""
    last_errors: dict[int, str]
    """After `infer_batch`: index in the batch -> why that row is NaN. Empty when every row succeeded."""

    def infer(self, obs: dict) -> dict:
        """One observation -> reply dict with validated "actions" (H, 7) float32 (openpi's call).
        Raises PolicyError."""
        ...

    def infer_batch(self, obs_list: list[dict]) -> np.ndarray:
        """B observations -> (B, H, 7) float32; failed rows are NaN and explained in `last_errors`."""
        ...


def validate_actions(actions: Any, min_horizon: int) -> np.ndarray:
    """Check one action chunk at the boundary: (H, 7) with H >= min_horizon, numeric, finite.

    Returns a float32 copy (H, 7); raises PolicyError saying what was wrong.
    """
    try:
        a = np.asarray(actions)
    except ValueError as e:  # ragged nested lists
        raise PolicyError(f"policy reply 'actions' is not an array: {e}") from e
    if a.dtype.kind not in "iuf":
        raise PolicyError(f"policy reply 'actions' has dtype {a.dtype}; expected a float array (H, {ACTION_DIM})")
    if a.ndim != 2 or a.shape[1] != ACTION_DIM:
        raise PolicyError(f"policy reply has shape {a.shape}; expected (H, {ACTION_DIM})")
    if a.shape[0] < min_horizon:
        raise PolicyError(
            f"policy reply 'actions' has {a.shape[0]} rows; the loop replans every {min_horizon} "
            f"actions, so it needs at least {min_horizon}"
        )
    with np.errstate(over="ignore"):  # float64 values beyond float32's range become inf, caught below
        a = a.astype(np.float32)
    if not np.isfinite(a).all():
        raise PolicyError(f"policy reply contains NaN/inf ({np.count_nonzero(~np.isfinite(a))} of {a.size} values)")
    return a


def validate_reply(reply: Any, min_horizon: int) -> np.ndarray:
    """Check a reply dict and its "actions" (see `validate_actions`); returns (H, 7) float32."""
    if not isinstance(reply, dict):
        raise PolicyError(f"policy reply is a {type(reply).__name__}; expected a dict with 'actions' (H, {ACTION_DIM})")
    if "actions" not in reply:
        raise PolicyError(f"policy reply is a dict without 'actions' (keys: {sorted(map(str, reply))})")
    return validate_actions(reply["actions"], min_horizon)


def stack_replies(chunks: Sequence[np.ndarray | None], horizon: int) -> np.ndarray:
    """Validated chunks (H_i, 7), None for a failed request -> (B, H, 7) float32, NaN rows for None.

    H = min H_i over the successful rows, so the batch is rectangular; `horizon` is used only when no
    row succeeded (or B = 0).
    """
    h = min((c.shape[0] for c in chunks if c is not None), default=horizon)
    out = np.full((len(chunks), h, ACTION_DIM), np.nan, np.float32)
    for i, c in enumerate(chunks):
        if c is not None:
            out[i] = c[:h]
    return out
