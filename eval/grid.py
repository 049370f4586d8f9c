"""The (task x condition x seed) grid the evaluation commands share: its arguments and its batch
layout. One batch per task holds every condition of every seed, so a seed's conditions share the
initial state and the shift schedule."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Grid:
    suite: object  # envs_mjx.suites.Suite
    tasks: list[int]
    conditions: list[str]
    seeds: int  # per task and condition: seeds 0..seeds-1

    def worlds(self) -> tuple[np.ndarray, list[str]]:
        """(seed per world (W,), condition per world): world w runs seed w % seeds under
        condition w // seeds, W = seeds x conditions."""
        seeds = np.tile(np.arange(self.seeds), len(self.conditions))
        return seeds, [c for c in self.conditions for _ in range(self.seeds)]


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--seeds", type=int, default=50, help="episodes per task and condition (seeds 0..N-1)")
    ap.add_argument("--tasks", default=None, help="comma-separated task indices (default: all)")
    ap.add_argument(
        "--condition",
        default="clean",
        help="clean, action_noise, target_shift, goal_shift, combined, a comma-separated list, or all",
    )


def parse(args: argparse.Namespace) -> Grid:
    """Validated grid; raises ValueError saying what was wrong."""
    from envs_mjx import perturb, suites

    if args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
    return Grid(
        suites.get_suite(args.suite),
        suites.parse_task_list(args.suite, args.tasks),
        perturb.parse_conditions(args.condition),
        args.seeds,
    )
