"""A policy that holds position with the gripper open: the baseline for transport benchmarks and tests."""

from __future__ import annotations

import numpy as np

from corrector.policy import ACTION_DIM, stack_replies
from corrector.policy.registry import register

GRIPPER_OPEN = -1.0  # LIBERO's gripper command: -1 open, +1 closed


@register("noop")
class NoopPolicy:
    """Every observation -> zero eef deltas, gripper open, for `horizon` steps. Ignores the observation."""

    def __init__(self, horizon: int = 10):
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1 (actions per chunk), got {horizon!r}")
        self.horizon = horizon
        self.metadata = {"policy": "noop", "action_horizon": horizon}
        self.last_errors: dict[int, str] = {}
        self._chunk = np.zeros((horizon, ACTION_DIM), np.float32)
        self._chunk[:, -1] = GRIPPER_OPEN  # the gripper command is the last action dimension

    def infer(self, obs: dict) -> dict:
        """-> {"actions": (H, 7) float32}, a fresh array each call."""
        return {"actions": self._chunk.copy()}

    def infer_batch(self, obs_list: list[dict]) -> np.ndarray:
        """(B,) observations -> (B, H, 7) float32."""
        return stack_replies([self._chunk] * len(obs_list), self.horizon)
