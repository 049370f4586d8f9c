"""Expert success per task: proves the MJX tasks are solvable, clean and under the protocol.

    python -m eval.expert --suite libero_object --seeds 50 [--tasks 0,3] [--condition clean]
    python -m eval.expert --suite libero_spatial --seeds 50 --condition all
    python -m eval.expert --scenes libero --suite libero_object --init-states 0:50 [--save-actions DIR]
    python -m eval.expert --scenes libero --suite libero_spatial --init-states 0:5 --backend reference

`--scenes libero` runs the expert on LIBERO's own scenes (`envs_mjx.libero_env`,
`envs_mjx.libero_expert`): episode e of a task starts from LIBERO's initial state e (openpi's
eval: its fixture poses, 10 wait steps), clean only, openpi's step cap. `--backend reference` runs
it closed loop in the original LIBERO instead (the reference venv, one episode at a time on the
CPU, ~15 s each). `--save-actions DIR` writes every action each episode executed from its
initial state, wait steps included, up to the step that first succeeded (where openpi's eval
stops), to `DIR/<suite>_<task>_<init>.npy` (written atomically as each task finishes); replay
them in the original with `python -m envs_mjx.crosscheck --expert-actions DIR`.

`--condition` takes one condition, a comma-separated list or `all`; all conditions of a task run
in one batch (seeds x conditions worlds) on the same seeds, so they share initial states and shift
schedules. Prints one line per task and condition, then one JSON line (last) with per-task,
per-condition and overall success and what the shifts did.
"""

from __future__ import annotations

import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import cli
from eval import grid


@cli.command
def main(argv=None):
    from envs_mjx.replay import BOX_BOX  # the box-box contact choices

    ap = cli.parser(__doc__)
    grid.add_arguments(ap)
    ap.add_argument("--max-steps", type=int, default=None, help="default: the suite's cap")
    ap.add_argument("--scenes", choices=("primitive", "libero"), default="primitive", help="which scenes")
    ap.add_argument(
        "--init-states", default="0:50", help="--scenes libero: LIBERO initial states (episodes), A:B or 0,3,7"
    )
    ap.add_argument("--backend", choices=("port", "reference"), default="port", help="--scenes libero: where to run")
    ap.add_argument("--save-actions", default=None, metavar="DIR", help="--scenes libero: write executed actions")
    ap.add_argument(
        "--box-box",
        default="primitive",
        choices=BOX_BOX,
        help="--scenes libero, port: MJX-Warp's box-box contacts, C MuJoCo's analytic ones (LIBERO's) or its GJK "
        "(envs_mjx.replay.warp_model); default %(default)s",
    )
    args = ap.parse_args(argv)
    if args.scenes == "libero":
        return libero_main(args)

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


def libero_main(args) -> int:
    """`--scenes libero` (module docstring)."""
    from envs_mjx import libero_data, libero_env, libero_expert, reference, replay, suites

    with cli.bad_input(ValueError, FileNotFoundError):
        if args.suite not in libero_data.SUITES:
            raise ValueError(f"unknown suite {args.suite!r}; LIBERO's suites are {', '.join(libero_data.SUITES)}")
        if args.condition != "clean":
            raise ValueError("--scenes libero runs the clean condition only (perturbations are not wired there yet)")
        names = libero_data.task_order(args.suite)
        tasks = (
            list(range(len(names)))
            if args.tasks is None
            else [reference.resolve_task(args.suite, t.strip())[0] for t in args.tasks.split(",")]
        )
        inits = libero_data.parse_inits(args.init_states)
        steps = suites.openpi_step_cap(args.suite) if args.max_steps is None else int(args.max_steps)
        if not 1 <= steps <= reference.MAX_ACTIONS - libero_env.LiberoConfig().wait_steps:
            raise ValueError(f"--max-steps must be in 1..{reference.MAX_ACTIONS - 10}, got {steps}")
        replay.check_assets(args.suite, tasks[0])
        out_dir = None
        if args.save_actions:
            out_dir = pathlib.Path(args.save_actions)
            out_dir.mkdir(parents=True, exist_ok=True)
    cfg = libero_env.LiberoConfig(box_box=args.box_box)
    result = {
        "scenes": "libero",
        "suite": args.suite,
        "backend": args.backend,
        **({"box_box": args.box_box} if args.backend == "port" else {}),
        "init_states": list(inits),
        "max_steps": steps,
        "device": str(jax.devices()[0]) if args.backend == "port" else "cpu (original LIBERO)",
        "tasks": {},
    }
    total = solved = 0
    for i in tasks:
        t0 = time.time()
        try:
            if args.backend == "port":
                env = libero_env.LiberoEnv(args.suite, i, nworld=len(inits), cfg=cfg)
                ok, when, actions, _ = libero_expert.rollout(env, np.asarray(inits), steps, progress=True)
                ok, when, actions = np.asarray(ok), np.asarray(when), np.asarray(actions)
                executed = [
                    libero_expert.executed_actions(actions[w], when[w], cfg.wait_steps, cfg.wait_action)
                    for w in range(len(inits))
                ]
            else:
                if list(inits) != list(range(len(inits))):
                    raise ValueError(
                        "--backend reference runs episodes in order from 0 (each reset redraws the fixtures as "
                        "openpi's eval does): pass --init-states 0:N"
                    )
                r = libero_expert.run_reference(args.suite, i, inits, steps, wait_steps=cfg.wait_steps)
                ok, when, executed = np.asarray(r["success"]), np.asarray(r["steps"]), r["actions"]
        except libero_expert.UnsupportedGoal as err:
            print(f"task {i}: skipped: {err}", flush=True)
            result["tasks"][str(i)] = {"name": names[i], "unsupported": str(err)}
            continue
        if out_dir is not None:
            for w, init in enumerate(inits):
                cli.save_npy(reference.actions_path(out_dir, args.suite, i, init), executed[w])
        total, solved = total + len(inits), solved + int(ok.sum())
        result["tasks"][str(i)] = {
            "name": names[i],
            "success": float(ok.mean()),
            "mean_steps": float(when[ok].mean()) if ok.any() else None,
            "failed_inits": [int(inits[w]) for w in np.flatnonzero(~ok)],
            "seconds": round(time.time() - t0, 1),
        }
        print(f"task {i}: success {ok.mean():6.1%} ({ok.sum()}/{len(inits)})  {names[i]}", flush=True)
    result["overall"] = solved / total if total else None
    cli.emit(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
