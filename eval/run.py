"""The paper's closed-loop evaluation: suites x tasks x configurations x conditions x seeds, into a
resumable results store.

    python -m eval.run                                   # the small default grid, a few minutes on a CPU
    python -m eval.run --suites libero_object,libero_spatial --configs no_assist,rule_prompt,learned_prompt \\
        --conditions clean,action_noise,target_shift,goal_shift,combined --episodes-per-condition 1000 \\
        --verifier runs/verifier/ckpt --out results/NAME [--tasks 0,3] [--policy ws://host:port] [--max-worlds N] \\
        [--devices all] [--shard I/N] [--refill]
    python -m eval.run --max-steps 20 --recovery-budget 10 --out results/smoke   # a shortened protocol
    python -m eval.report results/NAME                   # tables, figures, videos from the store

Defaults (the README's quick start): LIBERO-Object task 0, `no_assist,rule_prompt`, `clean,combined`,
2 episodes per condition, the embedded stand-in VLA (`scripted`), out `results/default`.

Grid. `--episodes-per-condition E` episodes of each (suite, configuration, condition) are spread
evenly over the selected tasks of the suite: seeds 0..E/T-1 of each of its T tasks (1000 over 10
tasks = seeds 0..99 per task). A count that T does not divide is refused (the table would weight the
tasks unequally). Every configuration and condition of a (task, seed) starts from the same initial
state with the same shift schedule (both functions of the seed alone, `envs_mjx.perturb`).

Batches. One task at a time (MJX batches worlds of one model); its (condition, seed, configuration)
worlds in that order, so the configurations of a seed sit side by side, cut into batches of at most
`--max-worlds` (default 4096 on a GPU, 8 on a CPU) of near-equal size, the last padded with copies
of its first world whose records are dropped. One `loop.run_episodes` call per batch, with a
`corrector.monitors.PerWorld` monitor that masks each configuration's triggers to its own worlds.
Each world's episode id (`episode_id`, the store's `episode`) is a function of (task, configuration,
condition, seed), so an episode is the same in any batch layout. The stand-in's chance draws
(`notice_prob`) are keyed by the loop's scenario id (seed, condition) instead, so all configurations
of a seed draw alike until a trigger parts their courses: the comparison is paired.

Onsets. Every batch also runs the privileged rule teacher as a loop observer
(`corrector.teacher.OnsetObserver`) in every configuration, No Assistance included: each record
carries `onsets`, the episode's env steps at which an observable failure event (any teacher event
but TIMEOUT) fired, counted as trigger steps are; `eval.stats` judges triggers against them. It
only watches: successes and triggers are those of a run without it.

Devices. `--devices all` (or a count) splits every batch's worlds evenly over the local devices
(`envs_mjx.env.Env(devices=...)`: a `jax.sharding.Mesh`, each device stepping and rendering its
own piece under `shard_map`); batches are then a multiple of the device count, `--max-worlds`
counts worlds over all devices (default 4096 per GPU, 8 per CPU device), and the host loop still
gathers every world's policy request into one call. Each device's piece is simulated exactly as a
one-device batch of those worlds would be, so a run over D devices gives the records of a
one-device run whose batches are those pieces (tested on CPU with
`XLA_FLAGS=--xla_force_host_platform_device_count=4`); other batch layouts differ only by MJX-Warp's
batch-dependent rounding (~1e-6 m per step on CPU), which can flip a borderline episode.
Several hosts: see docs/ARCHITECTURE.md (one process per host over its local devices).

Refill. A batch runs until its longest episode ends (580 env steps on LIBERO-Object: 280 normal
plus 3 x 100 recovery actions) while episodes average ~150, so most of a batch's world-steps belong
to finished episodes. `--refill` streams each task's episodes through one batch of at most
`--max-worlds` worlds instead, each finished world taking the next episode (`loop.run_episodes`);
choose `--max-worlds` below the task's episode count (e.g. 512 for 1,500) for it to matter. The
stream starts the conditions of long episodes first (`STREAM_ORDER`) so that it ends on short
clean ones. The records are those of separate batches up to MJX-Warp's batch rounding (identical
in the tests' short CPU grid; long perturbed episodes part as between any two layouts, see the
README's Determinism).

`--max-steps` (default: the suite's cap, 280 / 220), `--recovery-budget` (default 100 actions) and
`--shift-timing stage` (shifts timed by the reach's / the carry's progress instead of the paper's
step windows, `envs_mjx.perturb`) change the protocol and so belong to the results folder.

Store and resume. Each batch's records are committed in one transaction to `OUT/results.sqlite`
(`eval.store`) keyed by (suite, task, config, condition, seed, episode). A rerun skips the keys
already stored, so a killed run resumes losing at most the batch in flight (with `--refill`, the
episodes that ended are committed every `COMMIT_EVERY_S` seconds, their `batch_wall_s` the stream's
time so far, so a kill loses only the episodes running and those of the last few seconds);
rerunning a finished command does nothing new. The folder's protocol (loop, perturbation, gate and
teacher settings, policy, verifier and its hash, --tasks) must match the command's; suites,
configurations and conditions may be added by later runs, and a larger --episodes-per-condition
adds seeds (500 then 1000 runs seeds 0..49 of each task, then 50..99). Several processes may write
one folder at once only if they run disjoint shards (below); otherwise one writer per folder at a
time.

Shards. `--shard I/N` runs every N-th task of each suite from the I-th (0-based) with the grid and
protocol of the whole command (seeds per task count all tasks). N processes with shards 0/N .. N-1/N
together run the whole grid, into one folder or into several pooled with `eval.store merge`: on
one GPU they overlap one process's host work and compilation with another's simulation; over
hosts each takes a share. The records do not depend on the sharding (a task's batches are the same).
Processes sharing a GPU need `XLA_PYTHON_CLIENT_PREALLOCATE=false` (JAX otherwise reserves 75% of
the GPU's memory in each).

Every input is checked before anything is built (exit 2, the message says what to change): unknown
suite, task, condition or configuration, learned_prompt without an existing `--verifier`, a policy
server that does not answer within `PROBE_TIMEOUT_S`, a results folder of another protocol. A tqdm
bar shows episodes done, rate and ETA over the whole grid; a success table (suite x configuration x
condition) and one JSON line are printed last.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import hashlib
import json
import math
import os
import sys
import time

import numpy as np

from corrector import monitors
from envs_mjx import cli
from envs_mjx import suites as suites_mod
from eval import store as store_mod

DEFAULTS = {
    "suites": "libero_object",
    "tasks": "0",
    "configs": "no_assist,rule_prompt",
    "conditions": "clean,combined",
    "episodes": 2,
    "policy": "scripted",
    "out": "results/default",
    "max_policy_errors": 10,
}
GPU_MAX_WORLDS = 4096  # a whole task of the full protocol (3 x 5 x 100 = 1500 worlds) fits one batch; env
# throughput with rendering was measured up to 8192 worlds on one H200 (docs/BENCHMARKS.md)
CPU_MAX_WORLDS = 8  # on a CPU a step costs about the same for 2..8 worlds
PROBE_TIMEOUT_S = 3.0  # s to wait for a policy server before refusing to start
SEED_SPAN = 100_000  # seeds per (task, configuration, condition) that episode ids can tell apart
PAD_EPISODE = 2_000_000_000  # episode ids of padding worlds (above every real id)
# A refilled stream starts the conditions of long episodes first, so that its tail (the steps after
# the last refill, until the last episode ends) runs short clean episodes (LIBERO-Object means, in
# env steps: combined ~210, action noise ~180, target shift ~170, goal shift ~95, clean ~75).
STREAM_ORDER = ("combined", "action_noise", "target_shift", "goal_shift", "clean")
COMMIT_EVERY_S = 5.0  # a refilled stream commits the episodes that ended at most this often
ENV_CACHE_SIZE = 2  # compiled envs kept per process (a rerun or a test reuses them)

# (suite, task, nworld, devices, scene config) -> (Env, {config: monitor, ONSETS: its OnsetObserver})
_ENVS: collections.OrderedDict = collections.OrderedDict()
ONSETS = "onsets"  # the key of an env's `OnsetObserver` among its cached monitors (no configuration's name)


class ConfigError(ValueError):
    """A bad command line or results folder: reported as `error: ...`, exit code 2."""


class PolicyOutage(RuntimeError):
    """More episodes than `--max-policy-errors` could not be run because the policy failed."""


class _Failures:
    """Episodes whose policy failed: counted and kept out of the store (a rerun retries them)."""

    def __init__(self, limit: int):
        self.limit, self.count, self.first = limit, 0, None

    def keep(self, records: list[dict]) -> list[dict]:
        """The records that are outcomes; counts the others and raises PolicyOutage past the limit."""
        failed = [r for r in records if r["policy_error"] is not None]
        if failed and self.first is None:
            self.first = failed[0]["policy_error"]
        self.count += len(failed)
        return [r for r in records if r["policy_error"] is None]

    def check(self) -> None:
        if self.count > self.limit:
            raise PolicyOutage(
                f"stopped: {self.count} episodes could not be run (more than --max-policy-errors "
                f"{self.limit}); first error: {self.first}"
            )

    def message(self) -> str:
        return (
            f"{self.count} episodes could not be run because the policy failed (first error: {self.first}); "
            "none of them was stored: fix the policy (server) and rerun the same command to run them"
        )


@dataclasses.dataclass(frozen=True)
class Plan:
    """The grid of one command. `tasks[suite]` are its task indices; seeds 0..seeds_per_task[suite]-1.
    `shard` (i, n): this process runs every n-th of them from the i-th (`run_tasks`); the grid, and
    so the seeds per task, stay those of all tasks."""

    suites: tuple[str, ...]
    tasks: dict
    configs: tuple[str, ...]
    conditions: tuple[str, ...]
    episodes_per_condition: int
    shard: tuple[int, int] = (0, 1)

    def seeds_per_task(self, suite: str) -> int:
        return self.episodes_per_condition // len(self.tasks[suite])

    def run_tasks(self, suite: str) -> list[int]:
        i, n = self.shard
        return list(self.tasks[suite])[i::n]

    def keys(self, suite: str, task: int) -> list[tuple[str, str, int]]:
        """(config, condition, seed) of one task in batch order: condition, seed, then configuration."""
        return [
            (cfg, cond, seed)
            for cond in self.conditions
            for seed in range(self.seeds_per_task(suite))
            for cfg in self.configs
        ]

    def total(self) -> int:
        return (
            sum(len(self.run_tasks(s)) * self.seeds_per_task(s) for s in self.suites)
            * len(self.configs)
            * len(self.conditions)
        )


def episode_id(task: int, config: str, condition: str, seed: int) -> int:
    """The episode id a policy sees (and the store's `episode`): distinct over a suite's grid."""
    from envs_mjx import perturb

    return (
        (task * len(monitors.CONFIGS) + monitors.CONFIGS.index(config)) * len(perturb.CONDITIONS)
        + perturb.condition_index(condition)
    ) * SEED_SPAN + seed


def parse_shard(spec: str) -> tuple[int, int]:
    """`--shard I/N` -> (I, N) with 0 <= I < N; ConfigError otherwise."""
    try:
        i, n = (int(v) for v in spec.split("/"))
    except ValueError:
        raise ConfigError(f"--shard must be I/N (e.g. 0/2 and 1/2 for two processes), got {spec!r}") from None
    if n < 1 or not 0 <= i < n:
        raise ConfigError(f"--shard {spec}: need N >= 1 and 0 <= I < N (shards are numbered 0..N-1)")
    return i, n


def make_plan(
    suites: str,
    tasks: str | None,
    configs: str,
    conditions: str,
    episodes: int,
    shard: tuple[int, int] = (0, 1),
    scenes: str = "primitive",
) -> Plan:
    """Validated grid; ConfigError says what was wrong. `scenes` "libero": the suites and task
    indices are LIBERO's (`suites.task_list`), LIBERO-Goal included."""
    from envs_mjx import perturb

    try:
        names = [s.strip() for s in suites.split(",") if s.strip()]
        if not names:
            raise ValueError("no suite given; pass e.g. --suites libero_object")
        task_lists = {s: suites_mod.task_list(scenes, s, tasks) for s in names}  # validates the suite too
        conds = perturb.parse_conditions(conditions)
        cfgs = monitors.check_configs([c.strip() for c in configs.split(",") if c.strip()])
    except (ValueError, FileNotFoundError) as e:
        raise ConfigError(str(e)) from None
    if episodes < 1:
        raise ConfigError(f"--episodes-per-condition must be >= 1, got {episodes}")
    for s, ts in task_lists.items():
        if episodes % len(ts):
            lo, hi = episodes // len(ts) * len(ts), -(-episodes // len(ts)) * len(ts)
            raise ConfigError(
                f"--episodes-per-condition {episodes} does not spread evenly over the {len(ts)} "
                f"selected tasks of {s}; pass a multiple of {len(ts)} (e.g. {lo or hi} or {hi})"
            )
        if episodes // len(ts) > SEED_SPAN:
            raise ConfigError(f"at most {SEED_SPAN} seeds per task; {episodes // len(ts)} requested for {s}")
    for dup, what in (
        (names, "suite"),
        (conds, "condition"),
        (cfgs, "configuration"),
        *((ts, f"task of {s}") for s, ts in task_lists.items()),
    ):
        if len(set(dup)) != len(dup):
            raise ConfigError(f"a {what} is listed twice in {dup}")
    if shard[1] > 1 and all(len(ts) <= shard[0] for ts in task_lists.values()):
        raise ConfigError(
            f"--shard {shard[0]}/{shard[1]} gets no task: the selection has at most "
            f"{max(len(ts) for ts in task_lists.values())} tasks per suite; use fewer shards"
        )
    return Plan(tuple(names), task_lists, tuple(cfgs), tuple(conds), episodes, shard)


def protocol(
    loop_cfg,
    perturb_cfg,
    policy: str,
    episodes: int,
    verifier: dict | None,
    tasks: str = "all",
    policy_identity: dict | None = None,
    scenes: str = "primitive",
    init_states: str = "libero",
) -> dict:
    """The settings a results folder is bound to. `loop.max_steps` None: each suite's own cap; `gate`
    is Rule + Prompt's (Learned + Prompt's comes with its checkpoint, which `verifier.sha256` pins);
    `tasks` (the --tasks text) because it decides how many seeds each task gets; `policy_identity`
    what the policy said it is (`identity`), so another server behind the same address, or other
    knobs, cannot mix into a folder."""
    from corrector import gate, teacher
    from envs_mjx import perturb

    out = {
        "loop": dataclasses.asdict(loop_cfg),
        "perturb": perturb.config_record(perturb_cfg),  # the stage timing's keys only under it
        "gate": dataclasses.asdict(gate.GateConfig()),
        "teacher": dataclasses.asdict(teacher.TeacherConfig()),
        "policy": policy,
        "episodes_per_condition": episodes,
        "tasks": tasks,
    }
    if scenes != "primitive":  # folders written before LIBERO's scenes ran are primitive ones
        out["scenes"] = scenes
        out["init_states"] = init_states
    if policy_identity is not None:
        out["policy_identity"] = policy_identity
    if verifier is not None:  # the bytes are the protocol; the path is where they lay (store.INFO_KEYS)
        out["verifier"] = {"sha256": verifier["sha256"]}
        out["verifier_path"] = verifier["path"]
    return out


def loop_config(proto: dict, suite: str):
    """The `LoopConfig` of a stored protocol for one suite."""
    from corrector import loop
    from envs_mjx import suites

    fields = dict(proto["loop"])
    fields["max_steps"] = suites.step_cap(suite, fields["max_steps"])
    return loop.LoopConfig(**fields)


def perturb_config(proto: dict):
    """The `PerturbConfig` of a stored protocol (JSON lists back to tuples)."""
    from envs_mjx import perturb

    return perturb.PerturbConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in proto["perturb"].items()})


def checkpoint_hash(path: str) -> str:
    """sha256 over a checkpoint file, or over a directory's files (relative paths and bytes, sorted)."""
    h = hashlib.sha256()
    files = [path] if os.path.isfile(path) else sorted(os.path.join(d, f) for d, _, fs in os.walk(path) for f in fs)
    for f in files:
        h.update(os.path.relpath(f, path).encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def check_verifier(configs, path: str | None) -> dict | None:
    """{"path", "sha256"} when a configuration needs the verifier; ConfigError if it is missing."""
    if not any(c in monitors.NEEDS_VERIFIER for c in configs):
        return None
    if path is None:
        raise ConfigError(
            "learned_prompt needs the verifier checkpoint: pass --verifier PATH "
            "(train one with python -m train.verifier), or drop learned_prompt from --configs"
        )
    if not os.path.exists(path):
        raise ConfigError(f"verifier checkpoint {path} does not exist; pass the checkpoint train.verifier wrote")
    try:
        import corrector.learned  # noqa: F401  (fail here, before any env is built)
    except ImportError as e:
        raise ConfigError(f"learned_prompt needs corrector.learned, which failed to import ({e})") from None
    from corrector import checkpoint, verifiers

    try:  # the variant it names must be registered (or its module allowed): checked before any env is built
        meta = checkpoint.read_meta(path)
        verifiers.get(meta.get("model") if isinstance(meta, dict) else None)
    except (ValueError, TypeError, OSError) as e:
        raise ConfigError(f"verifier checkpoint {path}: {e}") from None
    return {"path": os.path.abspath(path), "sha256": checkpoint_hash(path)}


def check_libero_tasks(plan: Plan) -> None:
    """ConfigError unless the closed loop runs every selected task of LIBERO's scenes under every
    selected condition (``libero_env.check_closed_loop``)."""
    from envs_mjx import libero_env

    for suite in plan.suites:
        try:
            libero_env.check_closed_loop(suite, plan.run_tasks(suite), plan.conditions)
        except (ValueError, FileNotFoundError) as e:
            raise ConfigError(str(e)) from None


def identity(policy) -> dict:
    """What a policy says it is: an openpi server's metadata frame, or an embedded policy's metadata
    (its resolved knobs), as JSON values (anything else as its text)."""
    return json.loads(json.dumps(getattr(policy, "metadata", None) or {}, sort_keys=True, default=str))


def connect_policy(spec: str):
    """The policy of `--policy`; a ws:// server must answer within PROBE_TIMEOUT_S (ConfigError if not)."""
    from corrector.policy import PolicyError, registry

    try:
        if spec.startswith("ws://"):
            from corrector.policy.client import WebsocketPolicy

            WebsocketPolicy.from_uri(spec, connections=1, connect_timeout=PROBE_TIMEOUT_S).close()
        return registry.from_spec(spec)
    except (ValueError, PolicyError) as e:
        raise ConfigError(str(e)) from None


def parse_devices(spec: str) -> list:
    """`--devices`: 'all' or a count N -> the first N local JAX devices; ConfigError if unavailable."""
    from envs_mjx.env import pick_devices

    try:
        return pick_devices(spec)
    except ValueError as e:
        raise ConfigError(str(e)) from None


def device_label(devices) -> str:
    """How the store names where a batch ran: 'cuda:0', or '4 x cpu' for a batch sharded over devices."""
    return str(devices[0]) if len(devices) == 1 else f"{len(devices)} x {devices[0].device_kind}"


def get_env(suite: str, task: int, nworld: int, devices=None, **options):
    """The compiled env of (suite, task, nworld) over `devices` (None: the default device), cached
    (the last ENV_CACHE_SIZE). `options` (`envs_mjx.env.make`'s): `scenes` "primitive" (`Env` over
    the LIBERO-like scenes, `scene_config` an `envs_mjx.scene.SceneConfig`, None: the default scene)
    or "libero" (`LiberoEnv`: LIBERO's own scene, controller and, by `init_states`, its 50 initial
    states or seeded placements)."""
    return _cached(suite, task, nworld, devices, **options)[0]


def _cached(
    suite: str,
    task: int,
    nworld: int,
    devices=None,
    scene_config=None,
    scenes: str = "primitive",
    init_states: str = "libero",
):
    devices = tuple(devices) if devices is not None and len(devices) > 1 else None
    key = (suite, task, nworld, devices, scene_config, scenes, init_states)
    if key not in _ENVS:
        from envs_mjx import env as env_mod

        while len(_ENVS) >= ENV_CACHE_SIZE:
            _ENVS.popitem(last=False)
        env = env_mod.make(
            suite, task, nworld, devices, scenes=scenes, scene_config=scene_config, init_states=init_states
        )
        _ENVS[key] = (env, {})
    _ENVS.move_to_end(key)
    return _ENVS[key]


def task_monitor(env, config: str, verifier: str | None):
    """The monitor of `config` for `env`, built once per env (its jitted functions are reused)."""
    for e, mons in _ENVS.values():
        if e is env:
            if config not in mons:
                mons[config] = monitors.build(config, env, verifier)
            return mons[config]
    return monitors.build(config, env, verifier)


def task_onsets(env):
    """The `corrector.teacher.OnsetObserver` of `env`, built once per env (its jitted teacher step is
    reused by every batch)."""
    from corrector import teacher

    for e, mons in _ENVS.values():
        if e is env:
            if ONSETS not in mons:
                mons[ONSETS] = teacher.OnsetObserver()
            return mons[ONSETS]
    return teacher.OnsetObserver()


def batches(todo: list, max_worlds: int, multiple: int = 1) -> tuple[int, list[list]]:
    """(worlds per batch, near-equal batches of at most max_worlds keys). The batch size is a
    multiple of `multiple` (the device count; the last batch is padded), at most max_worlds
    rounded up to one."""
    cap = math.ceil(max_worlds / multiple) * multiple
    n = math.ceil(len(todo) / cap)
    size = math.ceil(math.ceil(len(todo) / n) / multiple) * multiple
    return size, [todo[i : i + size] for i in range(0, len(todo), size)]


def run_batch(
    env,
    policy,
    task: int,
    keys: list,
    cfg,
    perturb_cfg,
    verifier: str | None = None,
    progress=None,
    observers=(),
    monitors_by_config: dict | None = None,
    timing: dict | None = None,
    on_records=None,
) -> list[dict]:
    """Run (config, condition, seed) `keys` in one loop call: fewer than env.nworld are padded with
    worlds that repeat the first key under no_assist (records dropped); more refill the worlds as
    episodes end (`loop.run_episodes`). -> one `EpisodeRecord.as_dict()` per key, with "config"
    and "episode" added; `onsets` come from the env's `task_onsets` observer, which runs beside
    `observers`. `monitors_by_config` overrides the cached monitors (`task_monitor`).
    `on_records([record dict, ...])`, if given, also gets the keys' records as their episodes end."""
    from corrector import loop

    pad = max(0, env.nworld - len(keys))
    configs = [k[0] for k in keys] + ["no_assist"] * pad
    conds = [k[1] for k in keys] + [keys[0][1]] * pad
    seeds = np.array([k[2] for k in keys] + [keys[0][2]] * pad)
    ids = [episode_id(task, *k) for k in keys] + [PAD_EPISODE + j for j in range(pad)]
    mons = {c: (monitors_by_config or {}).get(c) or task_monitor(env, c, verifier) for c in set(configs)}
    monitor = on_refill = None
    if any(m is not None for m in mons.values()):
        monitor = monitors.PerWorld(mons, configs[: env.nworld])
        on_refill = lambda worlds, episodes: monitor.assign(worlds, [configs[e] for e in episodes])  # noqa: E731

    def as_dict(k, r):
        return {**r.as_dict(), "config": configs[k], "episode": ids[k]}

    on_end = None
    if on_records is not None:

        def on_end(ended):
            real = [as_dict(k, r) for k, r in ended if k < len(keys)]
            if real:
                on_records(real)

    records = loop.run_episodes(
        env,
        policy,
        seeds,
        conds,
        cfg,
        monitor=monitor,
        episode_ids=ids,
        perturb_cfg=perturb_cfg,
        progress=progress,
        observers=(*observers, task_onsets(env)),
        timing=timing,
        on_refill=on_refill,
        on_end=on_end,
    )
    return [as_dict(k, r) for k, r in enumerate(records[: len(keys)])]


def batch_line(suite: str, task: int, episodes: int, worlds: int, wall: float, timing: dict) -> str:
    """One log line per batch: where its wall time went (`loop.run_episodes(timing=...)`; a function's
    first-use compilation counts in its phase); the rest is env reset, the monitors' reset and
    bookkeeping."""
    phases = ("policy", "step", "monitor")
    rest = wall - sum(timing.get(p, 0.0) for p in phases)
    parts = ", ".join(f"{p} {timing.get(p, 0.0):.1f}" for p in phases)
    return (
        f"{suite} task {task}: {episodes} episodes in {worlds} worlds, {timing.get('steps', 0)} env steps, "
        f"{wall:.1f} s ({parts}, reset/compile/other {rest:.1f})"
    )


def success_table(records: list[dict], plan: Plan) -> str:
    """Text table: success % per suite x configuration (rows) and condition (columns)."""
    cells = _success_cells(records)
    head = f"{'suite':<16}{'config':<16}" + "".join(f"{c:>14}" for c in plan.conditions)
    lines = [head]
    for s in plan.suites:
        for cfg in plan.configs:
            vals = [cells.get((s, cfg, c)) for c in plan.conditions]
            lines.append(
                f"{s:<16}{cfg:<16}"
                + "".join((f"{100 * np.mean(v):.1f}% ({len(v)})" if v else "-").rjust(14) for v in vals)
            )
    return "\n".join(lines)


def add_protocol_arguments(ap: argparse.ArgumentParser) -> None:
    """The options that change the episode protocol (and so belong to a results folder)."""
    ap.add_argument("--max-steps", type=int, default=None, help="normal steps per episode (default: the suite's cap)")
    ap.add_argument("--recovery-budget", type=int, default=None, help="actions per intervention (default 100)")
    ap.add_argument(
        "--shift-timing",
        choices=("window", "stage"),
        default="window",
        help="when target / goal shifts happen: at a step drawn in the paper's windows, or at a drawn share "
        "of the reach / the carry (envs_mjx.perturb.PerturbConfig.timing); default %(default)s",
    )


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--suites", default=DEFAULTS["suites"], help="comma-separated: libero_object, libero_spatial")
    ap.add_argument("--tasks", default=DEFAULTS["tasks"], help="comma-separated task indices of every suite, or all")
    ap.add_argument("--configs", default=DEFAULTS["configs"], help=f"comma-separated: {', '.join(monitors.CONFIGS)}")
    ap.add_argument(
        "--conditions",
        default=DEFAULTS["conditions"],
        help="clean, action_noise, target_shift, goal_shift, combined (comma-separated) or all",
    )
    ap.add_argument(
        "--episodes-per-condition",
        type=int,
        default=DEFAULTS["episodes"],
        help="per suite, configuration and condition, spread evenly over the tasks",
    )
    ap.add_argument("--verifier", default=None, help="learned verifier checkpoint (needed by learned_prompt)")
    cli.add_allow_module(ap)
    ap.add_argument("--policy", default=DEFAULTS["policy"], help="embedded policy name or ws://host:port")
    suites_mod.add_scene_arguments(ap)
    ap.add_argument("--out", default=DEFAULTS["out"], help="results folder (created; reruns resume in it)")
    ap.add_argument(
        "--max-worlds",
        type=int,
        default=None,
        help=f"worlds per batch (default {GPU_MAX_WORLDS} on a GPU, {CPU_MAX_WORLDS} on a CPU)",
    )
    add_protocol_arguments(ap)
    ap.add_argument(
        "--refill",
        action="store_true",
        help="stream each task's episodes through --max-worlds worlds, a finished world taking the "
        "next episode (a batch no longer waits for its longest episode)",
    )
    ap.add_argument(
        "--shard",
        default="0/1",
        help="I/N: run every N-th task from the I-th (processes sharing a GPU or several hosts; "
        "one results folder or several merged with eval.store merge)",
    )
    ap.add_argument(
        "--devices", default="1", help="local devices to split each batch's worlds over: a count or 'all' (default 1)"
    )
    ap.add_argument(
        "--max-policy-errors",
        type=int,
        default=DEFAULTS["max_policy_errors"],
        metavar="N",
        help="stop once more than N episodes could not be run because the policy failed (they are "
        "never stored; a rerun retries them); default %(default)s",
    )


@cli.command
def main(argv=None, after_batch=None) -> int:
    """`after_batch(n_batches_committed)` is called after each commit (tests simulate a kill there)."""
    ap = cli.parser(__doc__)
    add_arguments(ap)
    args = ap.parse_args(argv)
    cli.import_allowed(args.allow_module)
    with cli.bad_input(ConfigError, store_mod.StoreError):
        return _run(args, after_batch)


def _run(args, after_batch) -> int:
    import jax

    from corrector import loop
    from envs_mjx import perturb

    plan = make_plan(
        args.suites,
        None if args.tasks == "all" else args.tasks,
        args.configs,
        args.conditions,
        args.episodes_per_condition,
        parse_shard(args.shard),
        args.scenes,
    )
    devices = parse_devices(args.devices)
    if args.scenes == "libero":
        check_libero_tasks(plan)
    try:
        suites_mod.check_scene_arguments(args)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    max_worlds = args.max_worlds
    if max_worlds is None:
        max_worlds = (GPU_MAX_WORLDS if jax.default_backend() == "gpu" else CPU_MAX_WORLDS) * len(devices)
    if max_worlds < 1:
        raise ConfigError(f"--max-worlds must be >= 1, got {max_worlds}")
    overrides = {
        k: v for k, v in (("max_steps", args.max_steps), ("recovery_budget", args.recovery_budget)) if v is not None
    }
    if any(v < 1 for v in overrides.values()):
        raise ConfigError(f"--max-steps and --recovery-budget must be >= 1, got {overrides}")
    if args.max_policy_errors < 0:
        raise ConfigError(f"--max-policy-errors must be >= 0, got {args.max_policy_errors}")
    loop_cfg = dataclasses.replace(loop.LoopConfig(max_steps=None), **overrides)
    verifier = check_verifier(plan.configs, args.verifier)
    policy = connect_policy(args.policy)
    try:
        proto = protocol(
            loop_cfg,
            perturb.PerturbConfig(timing=args.shift_timing),
            args.policy,
            plan.episodes_per_condition,
            verifier,
            args.tasks.replace(" ", ""),
            identity(policy),
            args.scenes,
            args.init_states,
        )
        with store_mod.writer_lock(args.out, shard=args.shard if plan.shard[1] > 1 else None):
            store = store_mod.Store.open(args.out, proto)
            return _run_grid(args, plan, store, policy, verifier, max_worlds, after_batch, devices)
    finally:
        if hasattr(policy, "close"):
            policy.close()


def _run_grid(args, plan: Plan, store, policy, verifier, max_worlds: int, after_batch, devices) -> int:
    from tqdm import tqdm

    proto = store.protocol()
    device = device_label(devices)
    ckpt = verifier["path"] if verifier else None
    t0, ran = time.time(), 0
    failures = _Failures(args.max_policy_errors)
    grid = {s: _grid_keys(plan, s) for s in plan.suites}
    commits = _Commits(store, device, failures, after_batch)
    stopped = None
    with store, tqdm(total=plan.total(), unit="ep", desc="eval.run", dynamic_ncols=True) as bar:
        errored = store.errored()
        if errored:
            bar.write(
                f"{args.out}: {errored} stored episodes carry a policy error; running them again", file=sys.stderr
            )
        done = {s: store.done_keys(s) for s in plan.suites}
        bar.update(sum(len(done[s] & grid[s]) for s in plan.suites))
        try:
            for suite in plan.suites:
                cfg, pcfg = loop_config(proto, suite), perturb_config(proto)
                for task in plan.run_tasks(suite):
                    todo = [k for k in plan.keys(suite, task) if (suite, task, *k) not in done[suite]]
                    if not todo:
                        continue
                    size, chunks = batches(todo, max_worlds, len(devices))
                    if args.refill:  # one loop call streams the task's episodes through `size` worlds
                        chunks = [sorted(todo, key=lambda k: STREAM_ORDER.index(k[1]))]
                    scenes = proto.get("scenes", "primitive")
                    env = get_env(
                        suite, task, size, devices, scenes=scenes, init_states=proto.get("init_states", "libero")
                    )
                    for keys in chunks:
                        ran += _run_chunk(env, policy, suite, task, keys, cfg, pcfg, ckpt, commits, bar, args.refill)
        except PolicyOutage as e:
            stopped = str(e)
        records = [r for s in plan.suites for r in store.records(suite=s) if _key(r) in grid[s]]
    print(success_table(records, plan))
    cells = _success_cells(records)
    success = {
        s: {
            c: {k: float(np.mean(cells[(s, c, k)])) for k in plan.conditions if (s, c, k) in cells}
            for c in plan.configs
        }
        for s in plan.suites
    }
    if failures.count:
        print(f"warning: {stopped + '; ' if stopped else ''}{failures.message()}", file=sys.stderr)
    cli.emit(
        {
            "out": args.out,
            "suites": list(plan.suites),
            "configs": list(plan.configs),
            "conditions": list(plan.conditions),
            "episodes_per_condition": plan.episodes_per_condition,
            "episodes": len(records),
            "episodes_run": ran,
            "policy_failures": failures.count,
            "stopped_early": stopped is not None,
            "seconds": round(time.time() - t0, 1),
            "device": device,
            "success": success,
        }
    )
    return cli.EXIT_INCOMPLETE if failures.count else 0


class _Commits:
    """Writes a batch's records to the store: in one transaction at its end, or (refill) every
    `COMMIT_EVERY_S` as its episodes end; policy-failed episodes are counted, never stored."""

    def __init__(self, store, device: str, failures: _Failures, after_batch=None):
        self.store, self.device, self.failures, self.after_batch = store, device, failures, after_batch
        self.count = 0  # commits so far (a test's after_batch simulates a kill after the n-th)

    def start(self, suite: str, task: int, worlds: int) -> None:
        self.suite, self.task, self.worlds = suite, task, worlds
        self.t0 = self.flushed = time.time()
        self.pending: list[dict] = []

    def stream(self, records: list[dict]) -> None:
        """`run_batch`'s on_records: keeps the records, committing every `COMMIT_EVERY_S`."""
        self.pending.extend(records)
        if time.time() - self.flushed >= COMMIT_EVERY_S:
            self.commit()

    def commit(self) -> None:
        """Stores the pending outcomes in one transaction; PolicyOutage once too many episodes failed."""
        ok = self.failures.keep(self.pending)
        wall = time.time() - self.t0
        self.store.insert(
            [
                store_mod.row(self.suite, self.task, r["config"], r["episode"], r, wall, self.worlds, self.device)
                for r in ok
            ]
        )
        self.pending, self.flushed = [], time.time()
        self.count += 1
        if self.after_batch is not None:
            self.after_batch(self.count)
        self.failures.check()


def _run_chunk(env, policy, suite, task, keys, cfg, pcfg, ckpt, commits: _Commits, bar, refill: bool) -> int:
    """One `run_batch` call over `keys`, committed; -> the episodes it ran."""
    commits.start(suite, task, env.nworld)
    shown = [0]

    def progress(finished, n):
        step = min(finished, len(keys)) - shown[0]
        if step > 0:
            bar.update(step)
            shown[0] += step

    timing: dict = {}
    recs = run_batch(
        env, policy, task, keys, cfg, pcfg, ckpt, progress, timing=timing, on_records=commits.stream if refill else None
    )
    bar.write(batch_line(suite, task, len(keys), env.nworld, time.time() - commits.t0, timing), file=sys.stderr)
    if not refill:
        commits.pending[:] = recs
    if commits.pending:
        commits.commit()
    bar.update(len(keys) - shown[0])
    return len(keys)


def _success_cells(records: list[dict]) -> dict:
    """(suite, config, condition) -> [success, ...]."""
    cells = collections.defaultdict(list)
    for r in records:
        cells[(r["suite"], r["config"], r["condition"])].append(r["success"])
    return dict(cells)


def _grid_keys(plan: Plan, suite: str) -> set:
    """The store's done keys (suite, task, config, condition, seed) of the plan's grid in one suite."""
    return {(suite, t, *k) for t in plan.run_tasks(suite) for k in plan.keys(suite, t)}


def _key(r: dict) -> tuple:
    return tuple(r[c] for c in store_mod.DONE_KEY)


if __name__ == "__main__":
    sys.exit(main())
