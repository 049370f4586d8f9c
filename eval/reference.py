"""A policy in the original LIBERO, driven as openpi's LIBERO example drives pi05: the cross-simulator check.

    python -m eval.reference --policy ws://127.0.0.1:8000 --suite libero_object --tasks 0,1 --init-states 0:25 \\
        --out results/reference_object
    python -m eval.reference --policy bc:runs/policy_object --suite libero_object --tasks 0 --init-states 0:5 --out R
    python -m eval.reference --first-request --suite libero_goal --tasks 0,5 --init-states 0:3

Each episode does what openpi's `examples/libero/main.py` does, in the original LIBERO (robosuite
1.4, MuJoCo 3, CPU; the reference venv of `envs_mjx.reference`, created on first use): one env per
task for all its episodes, so episode e's `env.reset()` draws openpi's episode-e fixture poses (the
resets of initial states not asked for are made too), then LIBERO's initial state e, 10 wait steps
of `[0, 0, 0, 0, 0, 0, -1]`, and then, every `--replan` steps, a request to the policy with what
openpi's client sends:

    observation/image, observation/wrist_image   the 256 px agentview and wrist frames turned 180
                                                 degrees and resized with padding to 224
                                                 (`envs_mjx.images.openpi_image`, the port's own)
    observation/state                            eef position, axis-angle of the eef quaternion,
                                                 gripper qpos (`libero_obs.openpi_state`)
    prompt                                       LIBERO's `task.language`

whose chunk's first `--replan` actions are executed, until LIBERO's success or openpi's step cap
(spatial 220, object 280, goal 300 steps after the wait; `--max-steps`). The cameras render only
on the steps whose observation the policy reads. The same initial states on the port:
`python -m eval.run --scenes libero --configs no_assist --conditions clean`.

`--first-request` runs no policy: it checks that the port asks a policy what the original asks. For
each initial state, the first request (after the wait) as `LiberoEnv.observe(images="policy")`
builds it on the port and as this loop builds it from the original's `env.step`: image RMSE per
view at 224 px (and against the port's image turned 180 degrees, for scale: a wrong orientation)
and the state's largest difference. One JSON line per task.

Writes `--out`/episodes.jsonl, one line per episode as it ends (appended and flushed: a crash loses
at most the episode in flight, and a rerun of the same command runs only the episodes not there;
before its line, `--out`/actions/<suite>_<task>_<init>.npy: every action the episode executed
from the initial state, the wait's included (float32), which `python -m envs_mjx.replay --actions`
replays open loop on the port (does the port's physics part from the original's on this episode?);
`--out`/run.json holds the settings, and a folder of other settings is refused). Episodes whose
policy failed are reported and not stored (exit 3; rerun to retry them). Prints per task success,
then one JSON line: per task and overall success, failed initial states, mean steps.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import time

import numpy as np

from envs_mjx import cli

WAIT_STEPS = 10  # openpi's num_steps_wait
REPLAN = 5  # openpi's replan_steps
EPISODES = "episodes.jsonl"
ACTIONS = "actions"  # folder of each episode's executed actions
RUN = "run.json"
#: What openpi's client reads of LIBERO's observations for `observation/state`.
STATE_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


def observation(obs: dict, prompt: str) -> dict:
    """openpi's request from LIBERO's observations of one `env.step` (`reference.Drive.step_observed`)."""
    import jax.numpy as jnp

    from envs_mjx import images, libero_obs

    views = np.stack([obs["agentview_image"], obs["robot0_eye_in_hand_image"]])
    agent, wrist = np.asarray(images.openpi_image(libero_obs.upright(jnp.asarray(views))))
    state = np.asarray(libero_obs.openpi_state({k: jnp.asarray(obs[k]) for k in STATE_KEYS}), np.float32)
    return {"observation/image": agent, "observation/wrist_image": wrist, "observation/state": state, "prompt": prompt}


def start_episode(drive, episode: int, executed: list | None = None) -> dict:
    """openpi's start of `episode` on `drive`: the resets of its earlier episodes (their fixture
    poses' draws), its own, the wait steps (appended to `executed`); -> LIBERO's observations of
    the last wait step."""
    from envs_mjx.libero_env import WAIT_ACTION

    while drive.resets < episode:
        drive.reset(drive.resets)
    drive.reset(episode)
    if executed is not None:
        executed.extend([WAIT_ACTION] * WAIT_STEPS)
    for _ in range(WAIT_STEPS - 1):
        drive.step(WAIT_ACTION)
    return drive.step_observed(WAIT_ACTION)[2]


def run_episode(
    drive, policy, episode: int, prompt: str, max_steps: int, replan: int = REPLAN, executed: list | None = None
) -> dict:
    """One openpi episode on `drive` (a `reference.Drive`, its resets made up to `episode`):
    {"success", "steps" (after the wait), "first_success_step" (or None), "policy_calls"}; every
    action executed from the initial state, the wait's included, is appended to `executed`.
    Raises `PolicyError` from the policy."""
    from corrector.policy import validate_actions

    executed = [] if executed is None else executed
    obs = start_episode(drive, episode, executed)
    success, plan, calls, steps = False, [], 0, 0  # openpi does not look at success in the wait
    while not success and steps < max_steps:
        if not plan:
            chunk = validate_actions(policy.infer(observation(obs, prompt))["actions"], replan)
            plan, calls = list(chunk[:replan]), calls + 1
        action = plan.pop(0)
        executed.append(action)
        if not plan and steps + 1 < max_steps:  # the next step queries the policy: observe this one
            success, _, obs = drive.step_observed(action)
        else:
            success, _ = drive.step(action)
        steps += 1
    return {"success": bool(success), "steps": steps, "first_success_step": steps if success else None,
            "policy_calls": calls}  # fmt: skip


def read_episodes(path: pathlib.Path) -> list[dict]:
    """The stored episodes; a last line cut by a crash is dropped (and cut from the file)."""
    if not path.exists():
        return []
    lines = path.read_text().splitlines(keepends=True)
    out, keep = [], 0
    for line in lines:
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break
        keep += len(line.encode())
    if len(out) < len(lines):
        with open(path, "r+b") as f:
            f.truncate(keep)
    return out


def open_run(out: pathlib.Path, settings: dict) -> list[dict]:
    """Creates `out` (or checks its run.json against `settings`); -> the episodes stored there."""
    out.mkdir(parents=True, exist_ok=True)
    run = out / RUN
    if run.exists():
        stored = json.loads(run.read_text())
        differ = sorted(k for k in set(stored) | set(settings) if stored.get(k) != settings.get(k))
        if differ:
            raise ValueError(
                f"{out} holds episodes of other settings ({', '.join(f'{k}: {stored.get(k)!r}' for k in differ)}); "
                "pass another --out or the same settings"
            )
    else:
        cli.write_json(str(run), settings)
    return read_episodes(out / EPISODES)


def summary(records: list[dict], suite: str, tasks: list[int], inits: tuple[int, ...]) -> dict:
    per_task = {}
    for task in tasks:
        rs = [r for r in records if r["task"] == task and r["init"] in inits]
        ok = [r for r in rs if r["success"]]
        per_task[str(task)] = {
            "episodes": len(rs),
            "success": len(ok) / len(rs) if rs else None,
            "failed_inits": sorted(r["init"] for r in rs if not r["success"]),
            "mean_steps": float(np.mean([r["steps"] for r in ok])) if ok else None,
        }
    done = [r for r in records if r["task"] in tasks and r["init"] in inits]
    overall = sum(r["success"] for r in done) / len(done) if done else None
    return {"suite": suite, "tasks": per_task, "episodes": len(done), "overall": overall}


def first_requests(suite: str, task: int, inits: tuple[int, ...]) -> dict:
    """The policy's first request at `inits` on the port and in the original (`--first-request`)."""
    from envs_mjx import libero_env, reference, sheet

    env = libero_env.LiberoEnv(suite, task, len(inits))
    port = env.observe(env.reset(np.asarray(inits)), images="policy")
    rmse = lambda a, b: round(sheet.rmse(a, b), 2)  # noqa: E731
    rows = []
    with reference.Drive(suite, task) as drive:
        for k, e in enumerate(inits):
            q = observation(start_episode(drive, e), env.prompt)
            row = {"init": e}
            for key, view in (("observation/image", "agentview"), ("observation/wrist_image", "wrist")):
                mine = np.asarray(port[view][k])
                row[view], row[f"{view}_turned"] = rmse(q[key], mine), rmse(q[key], mine[::-1, ::-1])
            row["state_max_abs"] = float(np.abs(q["observation/state"] - np.asarray(port["state"][k])).max())
            rows.append(row)
    return {"suite": suite, "task": task, "prompt": env.prompt, "rows": rows}


@cli.command
def main(argv=None) -> int:
    from envs_mjx import libero_data, reference, suites
    from eval import run as run_mod

    ap = cli.parser(__doc__)
    ap.add_argument("--policy", default=None, help="ws://host:port (openpi's protocol) or an embedded policy spec")
    ap.add_argument("--first-request", action="store_true", help="compare the port's first request with the original's")
    ap.add_argument("--suite", required=True, help=f"one of {', '.join(suites.LIBERO_SUITES)}")
    ap.add_argument("--tasks", default="0", help="comma-separated task indices (default 0), or all")
    ap.add_argument("--init-states", default="0:25", help="LIBERO initial states, A:B or 0,3,7 (default 0:25)")
    ap.add_argument("--replan", type=int, default=REPLAN, help="actions executed per chunk (openpi: 5)")
    ap.add_argument("--max-steps", type=int, default=None, help="steps after the wait (default: openpi's cap)")
    ap.add_argument("--out", default=None, help="results folder (created; a rerun continues it)")
    args = ap.parse_args(argv)
    if not args.first_request and (args.policy is None or args.out is None):
        ap.error("--policy and --out are needed (or --first-request)")
    with cli.bad_input(ValueError, FileNotFoundError, reference.ReferenceEnvError):
        tasks = suites.task_list("libero", args.suite, None if args.tasks == "all" else args.tasks)
        inits = libero_data.parse_inits(args.init_states)
    if args.first_request:
        with cli.bad_input(ValueError, FileNotFoundError, reference.ReferenceEnvError):
            reference.ensure_venv()
        for task in tasks:
            cli.emit(first_requests(args.suite, task, inits))
        return 0
    with cli.bad_input(ValueError, FileNotFoundError, reference.ReferenceEnvError):
        max_steps = suites.openpi_step_cap(args.suite) if args.max_steps is None else args.max_steps
        if max_steps < 1 or args.replan < 1:
            raise ValueError(f"--max-steps and --replan must be >= 1, got {max_steps} and {args.replan}")
        settings = {"suite": args.suite, "policy": args.policy, "replan": args.replan, "max_steps": max_steps,
                    "wait_steps": WAIT_STEPS, "seed": reference.DEFAULT_SEED}  # fmt: skip
        out = pathlib.Path(args.out)
        reference.ensure_venv()  # the original LIBERO's venv: says why it cannot be created, and how by hand
        records = open_run(out, settings)
        policy = run_mod.connect_policy(args.policy)
    from tqdm import tqdm

    from corrector.policy import PolicyError

    (out / ACTIONS).mkdir(exist_ok=True)
    done = {(r["task"], r["init"]) for r in records}
    todo = [(t, i) for t in tasks for i in sorted(set(inits)) if (t, i) not in done]
    failed = []
    try:
        with open(out / EPISODES, "a") as log, tqdm(total=len(todo), unit="ep", desc="eval.reference") as bar:
            for task in tasks:
                mine = [i for t, i in todo if t == task]
                if not mine:
                    continue
                prompt = libero_data.task_language(libero_data.task_order(args.suite)[task])
                with reference.Drive(args.suite, task) as drive:
                    for init in mine:
                        t0, executed = time.time(), []
                        try:
                            r = run_episode(drive, policy, init, prompt, max_steps, args.replan, executed)
                        except PolicyError as e:
                            failed.append(f"task {task} init {init}: {e}")
                            bar.update(1)
                            continue
                        rec = {
                            "suite": args.suite,
                            "task": task,
                            "init": init,
                            **r,
                            "seconds": round(time.time() - t0, 1),
                        }
                        path = reference.actions_path(out / ACTIONS, args.suite, task, init)
                        cli.save_npy(path, np.asarray(executed, np.float32))
                        log.write(json.dumps(rec) + "\n")
                        log.flush()
                        os.fsync(log.fileno())
                        records.append(rec)
                        bar.update(1)
    finally:
        if hasattr(policy, "close"):
            policy.close()
    s = summary(records, args.suite, tasks, inits)
    for task, row in s["tasks"].items():
        rate = "-" if row["success"] is None else f"{100 * row['success']:.1f}%"
        print(f"{args.suite} task {task}: success {rate} of {row['episodes']}; failed inits {row['failed_inits']}")
    if failed:
        print(f"warning: {len(failed)} episodes not run, the policy failed (first: {failed[0]}); rerun to retry them",
              file=sys.stderr)  # fmt: skip
    cli.emit({**s, "out": str(out), "policy_failures": len(failed)})
    return cli.EXIT_INCOMPLETE if failed else 0


if __name__ == "__main__":
    sys.exit(main())
