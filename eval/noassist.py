"""No Assistance (the frozen policy alone) or Rule + Prompt, per task, under the perturbation protocol.

    python -m eval.noassist --suite libero_object --seeds 50 [--tasks 0,3] [--condition clean|combined|all]
    python -m eval.noassist --suite libero_object --seeds 50 --config rule_prompt --condition combined
    python -m eval.noassist --suite libero_spatial --seeds 50 --condition clean,combined --policy ws://127.0.0.1:8000
    python -m eval.noassist --suite libero_object --seeds 8 --condition action_noise --arm-kp-scale 0.25

The embedded stand-in VLA (`scripted`) runs in-process by default; `--policy ws://host:port` uses
any OpenPI server. All conditions of a task share one batch (seeds x conditions worlds), so they
share initial states and shift schedules. Prints one line per task and condition, then one JSON line.
`python -m eval.run` is the paper's grid (all configurations in one batch, a resumable store); this
command is the quick per-task look.

`--arm-kp-scale S` multiplies the arm's joint servo stiffness (`robot.ControllerConfig.arm_kp`)
by S, to study how a softer arm changes what the policy does (the stand-in's motion model,
`track_ratio`, stays the one measured on the default arm). It is an experiment on the environment:
`eval.run`, `train.collect` and the shipped verifiers use the default arm.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import jax

from envs_mjx import cli
from eval import grid


@cli.command
def main(argv=None):
    ap = cli.parser(__doc__)
    grid.add_arguments(ap)
    ap.add_argument("--policy", default="scripted", help="embedded policy name or ws://host:port")
    ap.add_argument(
        "--config",
        default="no_assist",
        choices=("no_assist", "rule_prompt"),
        help="rule_prompt: the privileged teacher drives the gate and prompt recovery",
    )
    ap.add_argument(
        "--arm-kp-scale",
        type=float,
        default=1.0,
        help="multiply the arm's joint servo stiffness by this (default 1: LIBERO-like stiff servos)",
    )
    args = ap.parse_args(argv)

    from corrector import loop, monitors
    from corrector.policy import registry
    from envs_mjx import suites
    from eval import run

    with cli.bad_input():
        g = grid.parse(args)
        scene_config = arm_scene_config(args.arm_kp_scale)
        policy = registry.from_spec(args.policy)
    suite, tasks, conditions = g.suite, g.tasks, g.conditions
    cfg = loop.LoopConfig(max_steps=suites.step_cap(args.suite))
    result = {
        "suite": args.suite,
        "policy": args.policy,
        "config": args.config,
        "conditions": conditions,
        "seeds": args.seeds,
        "max_steps": cfg.max_steps,
        "arm_kp_scale": args.arm_kp_scale,
        "device": str(jax.devices()[0]),
        "tasks": {},
    }
    totals = {c: 0 for c in conditions}
    n_seed = args.seeds
    for i in tasks:
        t0 = time.time()
        env = run.get_env(args.suite, i, n_seed * len(conditions), scene_config=scene_config)
        seeds, conds = g.worlds()
        monitor = monitors.build(args.config, env)
        records = loop.run_episodes(env, policy, seeds, conds, cfg, monitor=monitor)
        summary = loop.summarize(records)
        entry = {"name": suite.tasks[i], "seconds": round(time.time() - t0, 1), "conditions": summary}
        for c in conditions:
            totals[c] += summary[c]["success"]
            print(
                f"task {i} {c:>12}: success {summary[c]['success_rate']:6.1%} ({summary[c]['success']}/{n_seed})"
                f"  triggers {summary[c]['triggers']}  policy errors {summary[c]['policy_errors']}  "
                f"{suite.tasks[i]}",
                flush=True,
            )
        result["tasks"][str(i)] = entry
    result["overall"] = {c: totals[c] / (n_seed * len(tasks)) for c in conditions}
    cli.emit(result)
    return 0


def arm_scene_config(scale: float):
    """The scene with the arm's servo stiffness scaled; None (the default scene) for 1. Raises
    ValueError for a scale that is not a positive number."""
    from envs_mjx import robot, scene

    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"--arm-kp-scale must be a positive number (1 is the default arm), got {scale}")
    if scale == 1.0:
        return None
    ctrl = robot.ControllerConfig()
    return scene.SceneConfig(controller=dataclasses.replace(ctrl, arm_kp=tuple(scale * k for k in ctrl.arm_kp)))


if __name__ == "__main__":
    sys.exit(main())
