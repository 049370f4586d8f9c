"""Verifier dataset: roll out the frozen policy under the protocol and record what a verifier sees.

    python -m train.collect --suite libero_object --episodes 120 \\
        --conditions clean,action_noise,target_shift,goal_shift,combined --out data/verifier/object
    [--tasks 0,3] [--policy ws://host:port] [--mix-recovery 0.5] [--shard-size 64] [--devices all]
    [--shift-timing stage]

`--episodes` in all, spread evenly over the selected tasks (120 over LIBERO-Object's 10 tasks = 12
per task, the paper's dataset size); a task's episode e runs under condition
`conditions[e % len(conditions)]` with seed e (`--seeds shared`: every task repeats the same
perturbation schedules and placements) or seed task * per_task + e (`--seeds distinct`: no two
episodes of the collection share one, so a split by seed holds out schedules as well as episodes).
Every `corrector.gate.SAMPLE_EVERY` (2) env steps it stores: agent-view and wrist RGB at 112x112
uint8, the 8-D state, the 7-D action actually executed (after noise), the teacher's stage and any
teacher failure event since the last sample. Rollouts are No Assistance; `--mix-recovery F` runs a
fraction F of the episodes as Rule + Prompt, so recovery behaviour is in the data too.

Layout (robomimic / LIBERO-like), one HDF5 shard per batch of episodes:

    shard_<task>_<first episode>.hdf5
      data/ attrs: suite, task, language
        demo_<episode>/ attrs: seed, condition, config, success, steps, perturbation (JSON)
          obs/agentview_rgb (T, 112, 112, 3) uint8   obs/eye_in_hand_rgb (T, 112, 112, 3) uint8
          obs/state (T, 8) float32                    actions (T, 7) float32
          labels/stage (T,) int8   labels/failure (T,) int8 (corrector.teacher.Failure)   labels/t (T,) int32
    manifest.json: the run's arguments and every finished shard with its episodes

Shards are written to a temporary name and renamed, then the manifest is rewritten the same way,
so a killed collection leaves no half-written file; rerunning the same command skips finished
shards and resumes with the first missing one.

`--devices all` (or a count) splits each shard's worlds over the local devices (`envs_mjx.env.Env`
with `devices`); a shard not divisible by the device count is padded with worlds that are not
stored. The data do not depend on it beyond MJX-Warp's batch-dependent rounding (see eval.run).
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from corrector.gate import SAMPLE_EVERY  # env steps between stored samples (the verifier's window stride)
from corrector.hooks import Observer
from envs_mjx import cli
from envs_mjx.suites import add_scene_arguments, check_scene_arguments

GOLDEN = 0.6180339887  # low-discrepancy sequence for choosing the Rule + Prompt share
_ENVS: dict = {}  # the compiled env of the task being collected, reused across shards and reruns


class Recorder(Observer):
    """Loop observer: buffers samples per world until the episode ends (host memory, uint8)."""

    def __init__(self, teacher_cfg=None):
        from corrector import teacher

        self.teacher_mod = teacher
        self.teacher_cfg = teacher_cfg or teacher.TeacherConfig()

    def reset(self, env, state) -> None:
        self.teacher = self.teacher_mod.Teacher.for_env(env, self.teacher_cfg)
        self.tstate = self.teacher.init(env.privileged(state))
        n = env.nworld
        self.buf = [
            {
                "agentview_rgb": [],
                "eye_in_hand_rgb": [],
                "state": [],
                "actions": [],
                "stage": [],
                "failure": [],
                "t": [],
            }
            for _ in range(n)
        ]
        self.pending_failure = np.zeros(n, np.int8)
        self.t = 0

    def on_step(self, env, state, executed, success, active) -> None:
        self.tstate, out = self.teacher.step(self.tstate, env.privileged(state), success)
        self.t += 1
        f = np.asarray(out.failure, np.int8)
        self.pending_failure = np.where(f != 0, f, self.pending_failure)
        if self.t % SAMPLE_EVERY:
            return
        obs = env.observe(state, images="verifier")
        arrays = {
            "agentview_rgb": np.asarray(obs["agentview"]),
            "eye_in_hand_rgb": np.asarray(obs["wrist"]),
            "state": np.asarray(obs["state"], np.float32),
            "actions": np.asarray(executed, np.float32),
            "stage": np.asarray(out.stage, np.int8),
            "failure": self.pending_failure,
        }
        for i in np.nonzero(active)[0]:
            b = self.buf[i]
            for k, v in arrays.items():
                b[k].append(v[i])
            b["t"].append(self.t)
        self.pending_failure = np.zeros_like(self.pending_failure)


def write_shard(
    path: str, suite: str, task: int, language: str, episodes: list[int], records, recorder, configs: list[str]
) -> None:
    """Atomic: writes `path + ".tmp"`, then renames."""
    import h5py

    tmp = path + ".tmp"
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs.update({"suite": suite, "task": task, "language": language})
        for e, rec, buf, cfg in zip(episodes, records, recorder.buf, configs):
            g = data.create_group(f"demo_{e}")
            g.attrs.update(
                {
                    "seed": rec.seed,
                    "condition": rec.condition,
                    "config": cfg,
                    "success": rec.success,
                    "steps": rec.steps,
                    "perturbation": json.dumps(rec.perturbation),
                    "triggers": json.dumps(rec.triggers),
                }
            )
            t = len(buf["t"])
            obs = g.create_group("obs")
            for k in ("agentview_rgb", "eye_in_hand_rgb"):
                obs.create_dataset(
                    k,
                    data=np.stack(buf[k]) if t else np.zeros((0, 112, 112, 3), np.uint8),
                    compression="gzip",
                    compression_opts=1,
                    chunks=True if t else None,
                )
            obs.create_dataset("state", data=np.asarray(buf["state"], np.float32).reshape(t, 8))
            g.create_dataset("actions", data=np.asarray(buf["actions"], np.float32).reshape(t, 7))
            lab = g.create_group("labels")
            lab.create_dataset("stage", data=np.asarray(buf["stage"], np.int8))
            lab.create_dataset("failure", data=np.asarray(buf["failure"], np.int8))
            lab.create_dataset("t", data=np.asarray(buf["t"], np.int32))
    os.replace(tmp, path)


def open_manifest(out: str, run_args: dict) -> dict:
    """The manifest of collection folder `out` (created empty for a new folder). UsageError if `out`
    cannot hold a collection, its manifest is unreadable, or it was made with other arguments;
    nothing in the folder is changed then."""
    path = os.path.join(out, "manifest.json")
    if os.path.exists(out) and not os.path.isdir(out):
        cli.fail(f"--out {out} is a file; pass a folder for the collection")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        cli.fail(f"cannot create --out {out} ({e.strerror or e}); pass a folder you can write")
    if not os.path.exists(path):
        return {"args": run_args, "shards": {}}
    try:
        with open(path) as f:
            manifest = json.load(f)
        stored, shards = manifest["args"], manifest["shards"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        cli.fail(
            f"{path} is not a readable collection manifest ({type(e).__name__}: {e}); it was left untouched: "
            "move the folder away or restore the file, then rerun"
        )
    if stored != run_args:
        cli.fail(
            f"{out} holds a collection made with other arguments ({stored}); use another --out or the same "
            "arguments to resume"
        )
    if not isinstance(shards, dict):
        cli.fail(f"{path}: 'shards' is not a mapping; restore the file or start a new --out")
    return manifest


@cli.command
def main(argv=None) -> int:
    ap = cli.parser(__doc__)
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--episodes", type=int, default=120, help="episodes in all, spread evenly over the tasks")
    ap.add_argument("--conditions", default="clean,action_noise,target_shift,goal_shift,combined")
    ap.add_argument("--tasks", default=None, help="comma-separated task indices (default: all)")
    ap.add_argument("--out", required=True, help="output folder (created; reruns resume in it)")
    ap.add_argument("--policy", default="scripted", help="embedded policy name or ws://host:port")
    ap.add_argument("--mix-recovery", type=float, default=0.0, help="fraction of episodes run as Rule + Prompt")
    ap.add_argument("--shard-size", type=int, default=64, help="episodes per batch and shard")
    ap.add_argument("--max-steps", type=int, default=None, help="default: the suite's cap")
    ap.add_argument(
        "--seeds", choices=("shared", "distinct"), default="shared", help="seed e per task, or one seed per episode"
    )
    ap.add_argument(
        "--shift-timing",
        choices=("window", "stage"),
        default="window",
        help="when target / goal shifts happen: at a step drawn in the paper's windows, or at a drawn share "
        "of the reach / the carry (envs_mjx.perturb.PerturbConfig.timing)",
    )
    ap.add_argument("--devices", default="1", help="local devices to split each shard's worlds over: a count or all")
    add_scene_arguments(ap)
    args = ap.parse_args(argv)

    from tqdm import tqdm

    from corrector import loop, monitors, teacher
    from corrector.policy import PolicyError
    from corrector.policy.registry import from_spec
    from envs_mjx import env as env_mod
    from envs_mjx import perturb, suites
    from envs_mjx.env import pick_devices

    with cli.bad_input(ValueError, FileNotFoundError, PolicyError):
        tasks = suites.task_list(args.scenes, args.suite, args.tasks)
        cfg = loop.LoopConfig(max_steps=suites.step_cap(args.suite, args.max_steps))
        perturb_cfg = perturb.PerturbConfig(timing=args.shift_timing)
        conditions = perturb.parse_conditions(args.conditions)
        if args.scenes == "libero":
            from envs_mjx import libero_env

            libero_env.check_closed_loop(args.suite, tasks, conditions)
        check_scene_arguments(args)
        if args.episodes < 1 or args.shard_size < 1:
            raise ValueError("--episodes and --shard-size must be >= 1")
        if args.episodes % len(tasks):
            raise ValueError(
                f"--episodes {args.episodes} does not spread evenly over {len(tasks)} tasks; "
                f"pass a multiple of {len(tasks)}"
            )
        if not 0.0 <= args.mix_recovery <= 1.0:
            raise ValueError(f"--mix-recovery {args.mix_recovery} is not a fraction in [0, 1]")
        policy = from_spec(args.policy)
        devices = pick_devices(args.devices)
    manifest_path = os.path.join(args.out, "manifest.json")
    run_args = {
        "suite": args.suite,
        "tasks": tasks,
        "episodes": args.episodes,
        "conditions": conditions,
        "policy": args.policy,
        "mix_recovery": args.mix_recovery,
        "shard_size": args.shard_size,
        "max_steps": args.max_steps,
        "sample_every": SAMPLE_EVERY,
    }
    if args.seeds != "shared":  # collections made before --seeds existed share them
        run_args["seeds"] = args.seeds
    if args.shift_timing != "window":  # collections made before --shift-timing existed are window-timed
        run_args["shift_timing"] = args.shift_timing
    if args.scenes != "primitive":  # collections made before LIBERO's scenes ran are primitive ones
        run_args["scenes"], run_args["init_states"] = args.scenes, args.init_states
    manifest = open_manifest(args.out, run_args)
    per_task = args.episodes // len(tasks)
    plan = [(i, e0) for i in tasks for e0 in range(0, per_task, args.shard_size)]
    total = args.episodes
    done = sum(len(s["episodes"]) for s in manifest["shards"].values())
    bar = tqdm(total=total, initial=done, unit="ep", desc=args.suite)
    t0 = time.time()
    for task, e0 in plan:
        name = f"shard_{task}_{e0}.hdf5"
        if name in manifest["shards"]:
            continue
        episodes = list(range(e0, min(e0 + args.shard_size, per_task)))
        n = len(episodes)
        worlds = -(-n // len(devices)) * len(devices)  # padded to the device count; extra worlds are not stored
        key = (args.suite, task, worlds, len(devices), args.scenes, args.init_states)
        if key not in _ENVS:  # one compiled env at a time (a task's shards share it)
            _ENVS.clear()
            _ENVS[key] = env_mod.make(
                args.suite, task, worlds, devices, scenes=args.scenes, init_states=args.init_states
            )
        env = _ENVS[key]
        conds = [conditions[e % len(conditions)] for e in episodes]
        # Rule + Prompt for a deterministic fraction of the episodes, by the episode's index in the
        # whole collection (by its index in the task alone, every task would pair the same
        # conditions with recovery).
        rule = np.array([((task * per_task + e) * GOLDEN) % 1.0 < args.mix_recovery for e in episodes])
        rec = Recorder()
        configs = ["rule_prompt" if r else "no_assist" for r in rule]
        pad = worlds - n
        masked = (
            monitors.PerWorld({"rule_prompt": teacher.RuleMonitor(env)}, configs + ["no_assist"] * pad)
            if rule.any()
            else None
        )
        seeds = [e + (task * per_task if args.seeds == "distinct" else 0) for e in episodes]
        records = loop.run_episodes(
            env,
            policy,
            np.asarray(seeds + [seeds[0]] * pad),
            conds + [conds[0]] * pad,
            cfg,
            monitor=masked,
            observers=[rec],
            perturb_cfg=perturb_cfg,
        )[:n]
        failed = [r.policy_error for r in records if r.policy_error is not None]
        if failed:  # a shard is all or nothing: a policy-failed episode is no training data
            bar.close()
            print(
                f"warning: {len(failed)} of {n} episodes of {name} could not be run because the policy failed "
                f"(first error: {failed[0]}); the shard was not written and the collection stopped: fix the "
                "policy (server) and rerun the same command to resume",
                file=sys.stderr,
            )
            return cli.EXIT_INCOMPLETE
        write_shard(os.path.join(args.out, name), args.suite, task, env.prompt, episodes, records, rec, configs)
        manifest["shards"][name] = {
            "task": task,
            "episodes": episodes,
            "success": [r.success for r in records],
            "samples": [len(b["t"]) for b in rec.buf],
        }
        cli.write_json(manifest_path, manifest)
        bar.update(n)
    bar.close()
    shards = manifest["shards"].values()
    summary = {
        "out": args.out,
        "episodes": sum(len(s["episodes"]) for s in shards),
        "samples": sum(sum(s["samples"]) for s in shards),
        "success_rate": float(np.mean([x for s in shards for x in s["success"]])) if shards else None,
        "seconds": round(time.time() - t0, 1),
    }
    cli.emit(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
