"""The `privileged/*` observation keys: simulator ground truth for policies that declare
`needs_privileged` in their metadata (the embedded stand-in VLA). The loop adds them in-process;
over the wire the client sends them only to servers that ask (a real openpi server never sees them).

Per world: the target's pose, the goal, the hand (`PRIVILEGED_KEYS`), and the task's geometry
(`privileged/task/*`, `TASK_KEYS`), which `task_consts` turns back into the expert's constants.
"""

from __future__ import annotations

import numpy as np

from envs_mjx import expert
from envs_mjx.env import Privileged

# Per-observation privileged keys: the target's pose, the goal, the hand, where a rim grasp pinches
# (NaN where the scene leaves it to the expert); the task's geometry.
PRIVILEGED_KEYS = ("target_pos", "target_quat", "goal_pos", "eef_pos", "eef_mat", "eef_vel", "fingers", "rim_dir")
TASK_KEYS = (
    "half", "grasp_rim", "goal_is_site", "goal_half_z", "rim_dir", "robot_xy", "surface_z", "down", "finger_axis",
)  # fmt: skip


def privileged_obs(env, priv: Privileged, idx=None) -> list[dict]:
    """Batch `Privileged` (N worlds) -> one dict of `privileged/*` keys (without episode and t)
    per world in `idx` (default: all)."""
    k = env.task_consts()
    n = priv.eef_pos.shape[0]
    idx = np.arange(n) if idx is None else np.asarray(idx)
    a = {
        "target_pos": priv.obj_pos[:, k.target],
        "target_quat": priv.obj_quat[:, k.target],
        "goal_pos": priv.goal_pos,
        "eef_pos": priv.eef_pos,
        "eef_mat": priv.eef_mat,
        "eef_vel": priv.eef_vel,
        "fingers": priv.fingers,
        "rim_dir": priv.rim_dir if priv.rim_dir is not None else np.full((n, 2), np.nan),
    }
    a = {name: np.asarray(v, np.float32)[idx] for name, v in a.items()}
    task = {
        "half": np.asarray(k.half, np.float32),
        "grasp_rim": k.grasp == "rim",
        "goal_is_site": k.goal_is_site,
        "goal_half_z": float(k.goal_half_z),
        "rim_dir": np.asarray(k.rim_dir if k.rim_dir is not None else (np.nan, np.nan), np.float32),
        "robot_xy": np.asarray(k.robot_xy, np.float32),
        "surface_z": float(k.surface_z),
        "down": np.asarray(k.down, np.float32),
        "finger_axis": np.asarray(k.finger_axis, np.float32),
    }
    task = {f"privileged/task/{n}": v for n, v in task.items()}
    return [{**{f"privileged/{n}": v[j] for n, v in a.items()}, **task} for j in range(len(idx))]


def task_consts(obs: dict) -> expert.TaskConsts:
    g = lambda n: obs[f"privileged/task/{n}"]  # noqa: E731
    rim = np.asarray(g("rim_dir"), np.float64)
    return expert.TaskConsts(
        target=0,
        half=tuple(float(v) for v in g("half")),
        grasp="rim" if bool(g("grasp_rim")) else "body",
        goal_is_site=bool(g("goal_is_site")),
        goal_half_z=float(g("goal_half_z")),
        rim_dir=None if np.isnan(rim).any() else tuple(rim),
        robot_xy=tuple(float(v) for v in g("robot_xy")),
        surface_z=float(g("surface_z")),
        down=tuple(map(tuple, np.asarray(g("down"), np.float64).tolist())),
        finger_axis=tuple(float(v) for v in g("finger_axis")),
    )
