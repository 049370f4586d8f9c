"""Expert success per task: proves the MJX tasks are solvable.

    python -m eval.expert --suite libero_object --seeds 50 [--tasks 0,3] [--condition clean]

Prints one line per task, then one JSON line (last) with per-task and overall success.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--seeds", type=int, default=50, help="episodes per task (seeds 0..N-1)")
    ap.add_argument("--tasks", default=None, help="comma-separated task indices (default: all)")
    ap.add_argument("--condition", default="clean", help="perturbation condition (only 'clean' so far)")
    ap.add_argument("--max-steps", type=int, default=None, help="default: the suite's cap")
    args = ap.parse_args(argv)

    from envs_mjx import expert, scene, suites
    from envs_mjx.env import Env

    try:
        suite = suites.get_suite(args.suite)
        tasks = suites.parse_task_list(args.suite, args.tasks)
        if args.condition != "clean":
            raise ValueError(f"condition {args.condition!r} is not available yet (envs_mjx.perturb is "
                             "not built); only 'clean' runs")
        if args.seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    steps = args.max_steps or suite.max_steps
    result = {"suite": args.suite, "condition": args.condition, "seeds": args.seeds, "max_steps": steps,
              "device": str(jax.devices()[0]), "tasks": {}}
    total = 0
    for i in tasks:
        t0 = time.time()
        env = Env(scene.build_scene(suites.load(args.suite, i)), nworld=args.seeds)
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(args.seeds))
        ok, when, _ = expert.rollout(env, keys, steps)
        ok = np.asarray(ok)
        total += int(ok.sum())
        rate = float(ok.mean())
        result["tasks"][str(i)] = {"name": suite.tasks[i], "success": rate,
                                   "mean_steps": float(np.asarray(when)[ok].mean()) if ok.any() else None}
        print(f"task {i}: success {rate:.1%} ({ok.sum()}/{args.seeds}) in {time.time() - t0:.0f}s  "
              f"{suite.tasks[i]}", flush=True)
    result["overall"] = total / (args.seeds * len(tasks))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
