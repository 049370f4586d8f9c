"""What `corrector.loop.run_episodes` calls on the objects it is given: `Monitor` and `Observer`.

    class Always(Monitor):          # a stateless monitor needs only __call__
        def __call__(self, env, state, t):
            n = env.nworld
            return np.ones(n, bool), np.full(n, int(Stage.UNKNOWN_FAILURE)), None

They live apart from the loop so that declaring one costs no JAX / MJX import: `corrector.monitors`
subclasses `Monitor` at import time, and `eval.run` imports it to validate its command line before
it builds anything.
"""

from __future__ import annotations

import numpy as np


class Monitor:
    """Decides interventions: the base class of every loop monitor. The loop calls

    - `reset(env, state)` once, on the batch's first state;
    - `reset_worlds(env, state, mask)` when worlds `mask` (N,) bool start new episodes (refill);
      `state` is the batch after their reset;
    - `on_step(env, state, success, executed)` after every env step: success (N,) bool, executed
      (N, 7) the actions applied (after noise);
    - `__call__(env, state, t)` every `LoopConfig.monitor_every` env steps, t the env steps since
      the batch began;
    - `period`, env steps of the monitor's own cycle (e.g. its gate interval): refills happen at
      multiples of it, so every episode samples in phase.

    Every hook but `__call__` defaults to nothing (period 1), which suits a stateless monitor; one
    that keeps per-world state overrides `reset` and `reset_worlds`.
    """

    @property
    def period(self) -> int:
        return 1

    def reset(self, env, state) -> None:
        pass

    def reset_worlds(self, env, state, mask: np.ndarray) -> None:
        pass

    def on_step(self, env, state, success, executed) -> None:
        pass

    def __call__(self, env, state, t: int) -> tuple[np.ndarray, np.ndarray, list | None]:
        """-> (trigger (N,) bool, routed stage (N,) int `Stage`, context: N `prompts.RecoveryRecord`s
        or None entries, or None for all; where there is none the loop builds a record of the
        routed stage with the scene's object and goal names)."""
        raise NotImplementedError(f"{type(self).__name__} must implement __call__(env, state, t)")


class Observer:
    """Watches a batch without acting on it (e.g. `train.collect.Recorder`,
    `corrector.teacher.OnsetObserver`). The loop calls

    - `reset(env, state)` once, on the batch's first state;
    - `on_step(env, state, executed (N, 7), success (N,), active (N,) bool)` after every env step,
      active: the worlds whose episode ran in it;
    - `record(world) -> dict` when the episode running in `world` ended, before the world is
      refilled: `corrector.loop.EpisodeRecord` fields the observer fills for that episode (e.g.
      {"onsets": [...]}); the default adds none;
    - `reset_worlds(env, state, mask)`, if the observer defines it, when worlds `mask` (N,) bool
      start new episodes (refill; `state` is the batch after their reset), as `Monitor.reset_worlds`.
      It has no default here: an observer that buffers per episode (a dataset recorder, a video
      strip) would mix two episodes of a world, so the loop refills worlds (more episodes than
      worlds) only when every observer defines it.

    A class with `reset` and `on_step` need not subclass this (`record` then adds nothing).
    """

    def reset(self, env, state) -> None:
        pass

    def on_step(self, env, state, executed, success, active) -> None:
        pass

    def record(self, world: int) -> dict:
        return {}
