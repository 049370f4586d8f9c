"""Benchmarks. Figures go to docs/BENCHMARKS.md with the command and the machine.

    python -m eval.bench env --suite libero_object --worlds 4096 --steps 200 [--render none|policy|schedule]

`env`: batched env steps per second with random LIBERO actions. --render policy adds both policy
cameras at 256x256 every 5 steps (the replan interval); --render schedule adds, on top, both
verifier cameras at 112x112 every 2 steps (the paper's schedule). Prints one JSON line last.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp

POLICY_RES, POLICY_EVERY = 256, 5  # openpi renders 256 and replans every 5 actions
VERIFIER_RES, VERIFIER_EVERY = 112, 2  # verifier windows are sampled every 2 env steps


def bench_env(suite: str, task: int, worlds: int, steps: int, render: str) -> dict:
    from envs_mjx import scene, suites
    from envs_mjx.env import Env

    env = Env(scene.build_scene(suites.load(suite, task)), nworld=worlds)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(worlds))
    act_key = jax.random.PRNGKey(1)

    def actions(t):
        a = 0.5 * jax.random.uniform(jax.random.fold_in(act_key, t), (worlds, 7), minval=-1, maxval=1)
        return a.at[:, 6].set(jnp.where(t % 40 < 20, -1.0, 1.0))

    actions = jax.jit(actions)

    def run(n_steps, state):
        out = None
        for t in range(n_steps):
            state = env.step(state, actions(t))
            if render in ("policy", "schedule") and t % POLICY_EVERY == 0:
                out = env.render(state, POLICY_RES)
            if render == "schedule" and t % VERIFIER_EVERY == 0:
                out = env.render(state, VERIFIER_RES)
        jax.block_until_ready(state.data.qpos)
        if out is not None:
            jax.block_until_ready(out)
        return state

    t0 = time.time()
    state = env.reset(keys)
    jax.block_until_ready(state.data.qpos)
    reset_s = time.time() - t0
    t0 = time.time()
    state = run(max(POLICY_EVERY * VERIFIER_EVERY, 2), state)  # compiles step, actions and renders
    compile_s = time.time() - t0
    t0 = time.time()
    state = run(steps, state)
    wall = time.time() - t0
    overflow = int(jnp.sum(state.data._impl.overflow)) if hasattr(state.data._impl, "overflow") else None
    return {"bench": "env", "suite": suite, "task": task, "worlds": worlds, "steps": steps, "render": render,
            "env_steps_per_s": worlds * steps / wall, "wall_s": wall, "reset_and_compile_s": reset_s,
            "step_compile_s": compile_s, "overflow_flags": overflow, "device": str(jax.devices()[0]),
            "device_kind": jax.devices()[0].device_kind}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    e = sub.add_parser("env", help="env steps per second")
    e.add_argument("--suite", default="libero_object")
    e.add_argument("--task", type=int, default=0)
    e.add_argument("--worlds", default="4096", help="comma-separated batch sizes")
    e.add_argument("--steps", type=int, default=200)
    e.add_argument("--render", default="none", choices=["none", "policy", "schedule"])
    args = ap.parse_args(argv)
    rows = []
    for w in [int(x) for x in args.worlds.split(",")]:
        r = bench_env(args.suite, args.task, w, args.steps, args.render)
        print(f"worlds={w} render={args.render}: {r['env_steps_per_s']:,.0f} env steps/s "
              f"(step compile {r['step_compile_s']:.1f}s, reset+compile {r['reset_and_compile_s']:.1f}s) "
              f"on {r['device_kind']}", flush=True)
        rows.append(r)
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
