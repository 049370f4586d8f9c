"""Monitors by configuration name, and one batch that mixes configurations world by world.

    monitor = PerWorld({"rule_prompt": RuleMonitor(env), "learned_prompt": learned}, configs)
    loop.run_episodes(env, policy, seeds, conditions, cfg, monitor=monitor)

`configs` (N,) names each world's configuration. Every inner monitor (a `hooks.Monitor`) sees the
whole batch (MJX batches over worlds, so a monitor costs the same for one world as for all) but only
its own worlds' triggers pass; `no_assist` worlds (no monitor) never trigger, so their records are
those of a `monitor=None` run. `reset`, `reset_worlds` and `on_step` are forwarded to each inner
monitor; `period` is the least common multiple of theirs.
"""

from __future__ import annotations

import math

import numpy as np

from corrector.hooks import Monitor
from corrector.stages import Stage

CONFIGS = ("no_assist", "rule_prompt", "learned_prompt")  # the paper's three, in its row order
NEEDS_VERIFIER = ("learned_prompt",)


def check_configs(names) -> list[str]:
    """Validated configuration names (ValueError naming the unknown ones and the known)."""
    names = list(names)
    bad = [c for c in names if c not in CONFIGS]
    if bad or not names:
        raise ValueError(
            f"unknown configuration(s) {', '.join(map(repr, bad)) or '(none given)'}; choose from {', '.join(CONFIGS)}"
        )
    return names


def build(config: str, env, verifier: str | None = None):
    """The monitor of one configuration over `env`'s batch: None for no_assist."""
    check_configs([config])
    if config == "no_assist":
        return None
    if config == "rule_prompt":
        from corrector import teacher

        return teacher.RuleMonitor(env)
    if verifier is None:
        raise ValueError("learned_prompt needs a verifier checkpoint; pass --verifier PATH")
    from corrector import learned  # imported only here: it pulls in the verifier's model code

    return learned.LearnedMonitor.load(verifier, env)


class PerWorld(Monitor):
    """A loop monitor that runs one monitor per configuration, each masked to its own worlds.

    Args:
        monitors: configuration name -> `hooks.Monitor` (None or absent for no_assist).
        configs: (N,) configuration name of each world; `assign` changes it for refilled worlds.
    """

    def __init__(self, monitors: dict, configs):
        self.configs = np.array(configs, dtype=object)
        self.monitors = {name: m for name, m in monitors.items() if m is not None}
        wrong = {name: type(m).__name__ for name, m in self.monitors.items() if not isinstance(m, Monitor)}
        if wrong:
            raise TypeError(
                f"monitors {wrong} do not subclass corrector.hooks.Monitor; subclass it (its hooks default to no-ops)"
            )

    @property
    def period(self) -> int:
        """Env steps of one cycle of every inner monitor: the least common multiple of their periods."""
        return math.lcm(1, *(m.period for m in self.monitors.values()))

    @property
    def parts(self):
        """[(monitor, world mask)] of the configurations that have worlds now."""
        return [(m, self.configs == name) for name, m in self.monitors.items() if (self.configs == name).any()]

    def assign(self, worlds, configs) -> None:
        """Worlds `worlds` now run episodes of `configs` (loop refill)."""
        unknown = set(configs) - set(self.monitors) - {"no_assist"}
        if unknown:
            raise ValueError(f"no monitor for configuration(s) {sorted(unknown)}; pass them to PerWorld")
        self.configs[np.asarray(worlds)] = list(configs)

    def reset(self, env, state) -> None:
        for m in self.monitors.values():
            m.reset(env, state)

    def reset_worlds(self, env, state, mask) -> None:
        for m in self.monitors.values():
            m.reset_worlds(env, state, mask)

    def on_step(self, env, state, success, executed=None) -> None:
        for m in self.monitors.values():
            m.on_step(env, state, success, executed)

    def __call__(self, env, state, t):
        n = env.nworld
        trig = np.zeros(n, bool)
        route = np.full(n, int(Stage.UNKNOWN_FAILURE), np.int32)
        ctx: list = [None] * n
        for m, mask in self.parts:
            tr, ro, cx = m(env, state, t)
            tr, ro = np.asarray(tr, bool), np.asarray(ro)
            trig |= tr & mask
            route = np.where(mask, ro, route)
            if cx is not None:
                for i in np.nonzero(mask)[0]:
                    ctx[i] = cx[i]
        return trig, route, ctx
