"""Expert success per task: proves the MJX tasks are solvable, clean and under the protocol.

    python -m eval.expert --suite libero_object --seeds 50 [--tasks 0,3] [--condition clean]
    python -m eval.expert --suite libero_spatial --seeds 50 --condition all

`--condition` takes one condition, a comma-separated list or `all`; all conditions of a task run
in one batch (seeds x conditions worlds) on the same seeds, so they share initial states and shift
schedules. Prints one line per task and condition, then one JSON line (last) with per-task,
per-condition and overall success and what the shifts did.
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import cli
from eval import grid


@cli.command
def main(argv=None):
    ap = cli.parser(__doc__)
    grid.add_arguments(ap)
    ap.add_argument("--max-steps", type=int, default=None, help="default: the suite's cap")
    args = ap.parse_args(argv)

    from envs_mjx import expert, perturb, scene, suites
    from envs_mjx.env import Env

    with cli.bad_input():
        g = grid.parse(args)
        steps = suites.step_cap(args.suite, args.max_steps)
    suite, tasks, conditions = g.suite, g.tasks, g.conditions
    result = {
        "suite": args.suite,
        "conditions": conditions,
        "seeds": args.seeds,
        "max_steps": steps,
        "device": str(jax.devices()[0]),
        "tasks": {},
    }
    totals = {c: 0 for c in conditions}
    n_seed, n_cond = args.seeds, len(conditions)
    for i in tasks:
        t0 = time.time()
        env = Env(scene.build_scene(suites.load(args.suite, i)), nworld=n_seed * n_cond)
        perturb.Perturber(env).check(conditions)
        seeds, conds = g.worlds()
        keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
        cond = jnp.array([perturb.condition_index(c) for c in conds])
        ok, when, _, ev = expert.rollout(env, keys, steps, conditions=cond)
        ok, when = np.asarray(ok).reshape(n_cond, n_seed), np.asarray(when).reshape(n_cond, n_seed)
        tgt, goal = np.asarray(ev.target).reshape(n_cond, n_seed), np.asarray(ev.goal).reshape(n_cond, n_seed)
        entry = {"name": suite.tasks[i], "seconds": round(time.time() - t0, 1), "conditions": {}}
        for j, c in enumerate(conditions):
            totals[c] += int(ok[j].sum())
            entry["conditions"][c] = {
                "success": float(ok[j].mean()),
                "mean_steps": float(when[j][ok[j]].mean()) if ok[j].any() else None,
                "target_shift": perturb.outcome_counts(tgt[j]),
                "goal_shift": perturb.outcome_counts(goal[j]),
            }
            print(
                f"task {i} {c:>12}: success {ok[j].mean():6.1%} ({ok[j].sum()}/{n_seed})  {suite.tasks[i]}", flush=True
            )
        result["tasks"][str(i)] = entry
        print(f"task {i}: {entry['seconds']:.0f}s", flush=True)
    result["overall"] = {c: totals[c] / (n_seed * len(tasks)) for c in conditions}
    cli.emit(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
