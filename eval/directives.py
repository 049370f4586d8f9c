"""Does Prompt Recovery's directive content matter? The directive-gain table.

    python -m eval.directives                                  # LIBERO-Object task 0, 2 seeds, the stand-in
    python -m eval.directives --suite libero_object --tasks all --episodes-per-condition 100 \\
        --policy bc:runs/policy_object --out results/directives_object [--scenes libero]
    python -m eval.directives --max-steps 20 --recovery-budget 10 --out results/directives_smoke
    python -m eval.directives merge results/directives_object results/dir_3 results/dir_7   # pool per-task folders

When the rule teacher triggers, the method appends a stage directive to the frozen policy's
instruction (`corrector.prompts.recovery_prompt`). A policy trained on recovery segments under
those directives (`train.demos`, `train.policy`) should recover better with the directive that
names the right stage than without one, and a wrong directive should not give that gain. This
command measures both on the states where the policy alone fails.

Protocol. For one suite (`--suite`), its tasks (`--tasks`, as `eval.run` reads them), scenes
(`--scenes primitive|libero`, `--init-states`), policy (`--policy`, a registry spec or ws://host:port,
default `eval.run`'s) and conditions (`--conditions`, default target_shift, goal_shift,
action_noise, combined: the perturbations whose failures are target shifts, failed grasps and drops),
`--episodes-per-condition E` seeds are spread over the tasks as `eval.run` spreads them (seeds
0..E/T-1 of each of the T tasks; E must be a multiple of T). Every (task, seed, condition) runs in
three arms, side by side in one batch of the task (`corrector.monitors.PerWorld`; batches of at most
`--max-worlds` worlds hold whole (seed, condition) triples):

- `none`: no monitor (No Assistance). Its episode id is `eval.run.episode_id(task, "no_assist",
  condition, seed)`, so its record is `eval.run`'s no_assist episode of that seed;
- `matched`: Rule + Prompt (`corrector.teacher.RuleMonitor`), the directive of the routed stage;
  episode id that of `eval.run`'s rule_prompt episode (the same record);
- `mismatched`: `RuleMonitor(mismatch=True)`: the same triggers, but the directive of
  `teacher.MISMATCHED_STAGE` of the routed stage (pick-side APPROACH / ALIGN / GRASP -> PLACE's,
  carry-side MOVE / PLACE -> ALIGN's, UNKNOWN_FAILURE's generic one kept); its episode ids are
  rule_prompt's plus `MISMATCHED_IDS`.

The three arms of a (task, seed, condition) start from the same state with the same perturbation
schedule (both functions of the seed, `envs_mjx.perturb`), and a stand-in policy's chance draws
are keyed by the loop's scenario (seed, condition), so the arms run alike until the first trigger
parts their courses: the comparison is paired.

Table. A state is a (task, seed, condition). Over the states where `none` failed, the success of
`matched` and `mismatched` on those same states (`none` is 0 there by construction) and the gains
in points, matched - none, mismatched - none and matched - mismatched, per condition and over all
conditions pooled ("all"); then the three success rates and both gains over all states. Intervals
are 95% percentile bootstraps clustered by (task, seed) (`corrector.metrics.bootstrap`: a seed's
conditions share its initial state, so they are resampled together).

Acceptance (the JSON's `acceptance.passes`), on the failed states of all conditions pooled, point
estimates: passes when there is at least one such state and

    matched - none >= 15 points  and  mismatched - none < 15 points  and  matched > mismatched

(the matched directive gives the gain, the mismatched one does not, and the matched beats it).
The intervals are reported beside it, not part of the rule.

Output. `OUT/directives.json` (the table, the acceptance, the settings and one record per episode:
arm, task, seed, condition, success, steps, triggers (a mismatched trigger's "stage" is the
directive's stage it sent), episode id, recovery actions, perturbation, onsets), written
atomically; `OUT/directives.md`, the table in Markdown, also printed; one JSON line last. A tqdm bar
counts episodes, and one timing line per batch goes to stderr.

Resume. `OUT/settings.json` (written first) binds the folder to the settings (suite, tasks,
conditions, episodes per condition, loop and perturbation protocol, policy and its identity,
scenes); each finished task's records go to `OUT/tasks/task_<T>.json` as it finishes, so a rerun of
the same command reuses the finished tasks and runs only the rest. A folder made with other settings
is refused (exit 2) naming the settings that differ. A task in which the policy failed for any
episode is not written (counted, warned about; the command exits 3 and a rerun retries it).

`--max-steps`, `--recovery-budget` and `--shift-timing` change the protocol as in `eval.run`.
Every input is checked before anything is built or written (exit 2 with a message).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import sys
import time

import numpy as np

from corrector import metrics, monitors
from envs_mjx import cli
from envs_mjx import suites as suites_mod
from eval import run
from eval import store as store_mod
from eval.labels import condition_label

ARMS = ("none", "matched", "mismatched")
# The eval.run configuration whose episode ids (and so, for none and matched, records) each arm shares.
ARM_CONFIG = {"none": "no_assist", "matched": "rule_prompt", "mismatched": "rule_prompt"}
# Added to rule_prompt's episode id for the mismatched arm: above every eval.run id (at most ~1.5e8
# for LIBERO-90's tasks) and its padding ids (run.PAD_EPISODE + world), so ids stay distinct.
MISMATCHED_IDS = 4_000_000_000
DEFAULTS = {
    "suite": "libero_object",
    "tasks": "0",
    "conditions": "target_shift,goal_shift,action_noise,combined",
    "episodes": 2,
    "policy": run.DEFAULTS["policy"],
    "out": "results/directives",
}
ACCEPT_POINTS = 15.0  # points the matched directive must gain on the failed states (and the mismatched not)
ALL = "all"  # the scope that pools every condition
SETTINGS_NAME, TASKS_DIR = "settings.json", "tasks"
JSON_NAME, MD_NAME = "directives.json", "directives.md"
ACCEPTANCE_RULE = (
    f"on the states where No Assistance failed, all conditions pooled: matched - none >= {ACCEPT_POINTS:g} "
    f"points and mismatched - none < {ACCEPT_POINTS:g} points and matched > mismatched"
)

# env -> its mismatched RuleMonitor, built once per env (its jitted teacher step is reused);
# the matched one is eval.run's cached rule_prompt monitor (`run.task_monitor`).
_MISMATCHED: collections.OrderedDict = collections.OrderedDict()


@dataclasses.dataclass(frozen=True)
class Job:
    """A validated command: what to run and the settings its folder is bound to."""

    suite: str
    tasks: tuple[int, ...]
    conditions: tuple[str, ...]
    seeds: int  # per task: seeds 0..seeds-1
    settings: dict
    max_worlds: int  # worlds per batch, a multiple of len(ARMS)

    def keys(self) -> list[tuple[str, str, int]]:
        """(arm, condition, seed) of one task in batch order: condition, seed, then arm."""
        return [(arm, c, s) for c in self.conditions for s in range(self.seeds) for arm in ARMS]

    def total(self) -> int:
        return len(self.tasks) * len(self.keys())


def episode_id(task: int, arm: str, condition: str, seed: int) -> int:
    """The episode id of an arm's episode: eval.run's of its configuration (`ARM_CONFIG`), the
    mismatched arm's moved up by `MISMATCHED_IDS`."""
    base = run.episode_id(task, ARM_CONFIG[arm], condition, seed)
    return base + MISMATCHED_IDS if arm == "mismatched" else base


def task_batches(keys: list, max_worlds: int) -> tuple[int, list[list]]:
    """(worlds per batch, batches) of one task's keys, near-equal and at most `max_worlds` worlds,
    each holding whole (condition, seed) triples of the three arms (`run.batches` over triples)."""
    n = len(ARMS)
    triples = [keys[i : i + n] for i in range(0, len(keys), n)]
    size, chunks = run.batches(triples, max(1, max_worlds // n))
    return size * n, [[k for t in chunk for k in t] for chunk in chunks]


def arm_monitors(env) -> dict:
    """{arm: monitor} of an env's batch: matched = eval.run's rule_prompt monitor, mismatched a
    `RuleMonitor(mismatch=True)`; none has none."""
    from corrector import teacher

    cached = _MISMATCHED.get(id(env))
    if cached is None or cached[0] is not env:  # an id can be reused once its env is gone
        while len(_MISMATCHED) >= run.ENV_CACHE_SIZE:
            _MISMATCHED.popitem(last=False)
        cached = _MISMATCHED[id(env)] = (env, teacher.RuleMonitor(env, mismatch=True))
    return {"matched": run.task_monitor(env, "rule_prompt", None), "mismatched": cached[1]}


def run_batch(env, policy, suite: str, task: int, keys: list, cfg, perturb_cfg, progress=None, timing=None) -> list:
    """Run (arm, condition, seed) `keys` in one loop call (fewer than env.nworld are padded with
    copies of the first key under `none`, records dropped) -> one record dict per key:
    `loop.EpisodeRecord.as_dict()` with suite, task, arm and episode added. The env's
    `teacher.OnsetObserver` runs beside, as in eval.run, so records carry onsets."""
    from corrector import loop

    pad = env.nworld - len(keys)
    arms = [k[0] for k in keys] + ["none"] * pad
    conds = [k[1] for k in keys] + [keys[0][1]] * pad
    seeds = np.array([k[2] for k in keys] + [keys[0][2]] * pad)
    ids = [episode_id(task, *k) for k in keys] + [run.PAD_EPISODE + j for j in range(pad)]
    records = loop.run_episodes(
        env,
        policy,
        seeds,
        conds,
        cfg,
        monitor=monitors.PerWorld(arm_monitors(env), arms),
        episode_ids=ids,
        perturb_cfg=perturb_cfg,
        progress=progress,
        observers=(run.task_onsets(env),),
        timing=timing,
    )
    return [
        {**r.as_dict(), "suite": suite, "task": task, "arm": arms[k], "episode": ids[k]}
        for k, r in enumerate(records[: len(keys)])
    ]


# --- the table -----------------------------------------------------------------------------------
def states(records: list[dict]) -> dict:
    """{(task, seed, condition): {arm: success}} of the states all three arms ran."""
    by = collections.defaultdict(dict)
    for r in records:
        by[(r["task"], r["seed"], r["condition"])][r["arm"]] = bool(r["success"])
    return {k: v for k, v in by.items() if all(a in v for a in ARMS)}


def table(records: list[dict], conditions, n_resamples: int = metrics.BOOTSTRAP_RESAMPLES, seed: int = 0) -> dict:
    """The directive-gain table of per-episode records (dicts with task, seed, condition, arm,
    success). -> {"scopes": [conditions..., ALL], "failed": {scope: block}, "all": {scope: block}}:
    "failed" over the states where `none` failed, "all" over every state. A block: "states" (the
    count), per arm {"successes", "rate", "low", "high"} (%), and gains {"points", "low", "high"}
    (points) "matched_gain" (matched - none), "mismatched_gain" (mismatched - none) and
    "matched_vs_mismatched"; intervals: `metrics.bootstrap` clustered by (task, seed). An empty
    block has None values."""
    st = states(records)
    scopes = [*conditions, ALL]
    out = {"scopes": scopes, "failed": {}, "all": {}}
    for scope in scopes:
        keys = sorted(k for k in st if scope == ALL or k[2] == scope)
        out["all"][scope] = _block(keys, st, n_resamples, seed)
        out["failed"][scope] = _block([k for k in keys if not st[k]["none"]], st, n_resamples, seed)
    return out


GAINS = {"matched_gain": ("matched", "none"), "mismatched_gain": ("mismatched", "none")}
GAINS["matched_vs_mismatched"] = ("matched", "mismatched")


def _block(keys: list, st: dict, n_resamples: int, seed: int) -> dict:
    """One row of the table over the states `keys` (see `table`)."""
    succ = {a: np.array([st[k][a] for k in keys], float) for a in ARMS}
    clusters = np.array([k[0] * run.SEED_SPAN + k[1] for k in keys], np.int64)  # (task, seed)

    def boot(values: np.ndarray) -> dict:
        if not len(keys):
            return {"estimate": None, "low": None, "high": None}
        b = metrics.bootstrap(lambda i: 100.0 * values[i].mean(), clusters, n_resamples, seed)
        return {"estimate": b["estimate"], "low": b["low"], "high": b["high"]}

    block: dict = {"states": len(keys)}
    for a in ARMS:
        b = boot(succ[a])
        block[a] = {"successes": int(succ[a].sum()), "rate": b["estimate"], "low": b["low"], "high": b["high"]}
    for name, (a, b) in GAINS.items():
        g = boot(succ[a] - succ[b])
        block[name] = {"points": g["estimate"], "low": g["low"], "high": g["high"]}
    return block


def acceptance(tab: dict) -> dict:
    """The acceptance rule (`ACCEPTANCE_RULE`, the module docstring) on `table`'s failed states of
    ALL: {"rule", "states", "matched_gain", "mismatched_gain", "passes"}."""
    row = tab["failed"][ALL]
    m, x = row["matched_gain"]["points"], row["mismatched_gain"]["points"]
    passes = bool(row["states"] > 0 and m >= ACCEPT_POINTS and x < ACCEPT_POINTS and m > x)
    return {
        "rule": ACCEPTANCE_RULE,
        "states": row["states"],
        "matched_gain": m,
        "mismatched_gain": x,
        "matched_gain_interval": [row["matched_gain"]["low"], row["matched_gain"]["high"]],
        "mismatched_gain_interval": [row["mismatched_gain"]["low"], row["mismatched_gain"]["high"]],
        "passes": passes,
    }


def _num(x, signed: bool = False) -> str:
    return "-" if x is None or np.isnan(x) else (f"{x:+.1f}" if signed else f"{x:.1f}")


def _rate(c: dict) -> str:
    return "-" if c["rate"] is None else f"{_num(c['rate'])}% [{_num(c['low'])}, {_num(c['high'])}]"


def _gain(g: dict) -> str:
    return (
        "-" if g["points"] is None else f"{_num(g['points'], True)} [{_num(g['low'], True)}, {_num(g['high'], True)}]"
    )


def markdown(tab: dict, acc: dict, title: str) -> str:
    """The table as Markdown: the failed states, all states, and the acceptance line."""
    head = "| condition | states | No Assistance | matched | mismatched | matched - none | mismatched - none |"
    rule = "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"

    def rows(part: str) -> list[str]:
        out = []
        for scope in tab["scopes"]:
            b = tab[part][scope]
            label = "All conditions" if scope == ALL else condition_label(scope)
            cells = [label, str(b["states"]), *(_rate(b[a]) for a in ARMS), _gain(b["matched_gain"])]
            out.append("| " + " | ".join([*cells, _gain(b["mismatched_gain"])]) + " |")
        return out

    verdict = "passes" if acc["passes"] else "does not pass"
    return "\n".join(
        [
            f"# {title}",
            "",
            "Success % [95% bootstrap over (task, seed)] and gains in points. From the states where No "
            "Assistance failed (the same task, seed and condition in every arm):",
            "",
            head,
            rule,
            *rows("failed"),
            "",
            "All states:",
            "",
            head,
            rule,
            *rows("all"),
            "",
            f"Acceptance ({acc['rule']}): {verdict} (matched {_num(acc['matched_gain'], True)}, mismatched "
            f"{_num(acc['mismatched_gain'], True)} points over {acc['states']} failed states).",
            "",
        ]
    )


# --- the command ---------------------------------------------------------------------------------
def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--suite", default=DEFAULTS["suite"], help="one suite: libero_object, libero_spatial (libero_goal)")
    ap.add_argument("--tasks", default=DEFAULTS["tasks"], help="comma-separated task indices, or all")
    ap.add_argument(
        "--conditions",
        default=DEFAULTS["conditions"],
        help="comma-separated perturbation conditions, or all (default %(default)s)",
    )
    ap.add_argument(
        "--episodes-per-condition",
        type=int,
        default=DEFAULTS["episodes"],
        help="seeds per condition, spread evenly over the tasks (each runs in all three arms)",
    )
    ap.add_argument("--policy", default=DEFAULTS["policy"], help="embedded policy spec or ws://host:port")
    suites_mod.add_scene_arguments(ap)
    ap.add_argument("--out", default=DEFAULTS["out"], help="output folder (created; reruns resume in it)")
    ap.add_argument(
        "--max-worlds",
        type=int,
        default=None,
        help=f"worlds per batch, rounded down to whole triples of arms (default {run.GPU_MAX_WORLDS} on a GPU, "
        f"{run.CPU_MAX_WORLDS} on a CPU)",
    )
    run.add_protocol_arguments(ap)


@cli.command
def main(argv=None, after_task=None) -> int:
    """`after_task(task)` is called after each task's records are written (tests simulate a kill there)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["merge"]:
        mp = cli.parser(
            "Pool eval.directives folders (one per task, say) into OUT: python -m eval.directives merge OUT DIR ..."
        )
        mp.add_argument("out")
        mp.add_argument("folders", nargs="+")
        margs = mp.parse_args(argv[1:])
        with cli.bad_input(run.ConfigError, store_mod.StoreError):
            cli.emit(merge(margs.out, margs.folders))
        return 0
    ap = cli.parser(__doc__)
    add_arguments(ap)
    args = ap.parse_args(argv)
    with cli.bad_input(run.ConfigError, store_mod.StoreError):
        job, policy = prepare(args)
        try:
            check_folder(args.out, job.settings)
            with store_mod.writer_lock(args.out):
                return _run(args, job, policy, after_task)
        finally:
            if hasattr(policy, "close"):
                policy.close()


def prepare(args) -> tuple[Job, object]:
    """(the validated command, its policy) (run.ConfigError says what is wrong); builds no env and
    writes nothing. The policy is connected last, once everything else is valid."""
    import jax

    from corrector import loop
    from envs_mjx import perturb

    suite = args.suite.strip()
    if not suite:
        raise run.ConfigError("no suite given; pass --suite, e.g. --suite libero_object")
    if "," in suite:
        raise run.ConfigError(f"--suite takes one suite, got {args.suite!r}; run one command per suite")
    plan = run.make_plan(
        suite,
        None if args.tasks == "all" else args.tasks,
        "no_assist,rule_prompt",  # the configurations whose episodes the arms share (validation only)
        args.conditions,
        args.episodes_per_condition,
        scenes=args.scenes,
    )
    if args.scenes == "libero":
        run.check_libero_tasks(plan)
    try:
        suites_mod.check_scene_arguments(args)
    except ValueError as e:
        raise run.ConfigError(str(e)) from None
    max_worlds = args.max_worlds
    if max_worlds is None:
        max_worlds = run.GPU_MAX_WORLDS if jax.default_backend() == "gpu" else run.CPU_MAX_WORLDS
    if max_worlds < len(ARMS):
        raise run.ConfigError(
            f"--max-worlds must be >= {len(ARMS)} (the three arms of a seed share a batch), got {max_worlds}"
        )
    overrides = {
        k: v for k, v in (("max_steps", args.max_steps), ("recovery_budget", args.recovery_budget)) if v is not None
    }
    if any(v < 1 for v in overrides.values()):
        raise run.ConfigError(f"--max-steps and --recovery-budget must be >= 1, got {overrides}")
    loop_cfg = dataclasses.replace(loop.LoopConfig(max_steps=None), **overrides)
    policy = run.connect_policy(args.policy)
    proto = run.protocol(
        loop_cfg,
        perturb.PerturbConfig(timing=args.shift_timing),
        args.policy,
        plan.episodes_per_condition,
        None,
        args.tasks.replace(" ", ""),
        run.identity(policy),
        args.scenes,
        args.init_states,
    )
    settings = {
        "command": "eval.directives",
        "suite": suite,
        "conditions": list(plan.conditions),
        "arms": list(ARMS),
        "mismatched_stage": _mismatch_map(),
        **proto,
    }
    job = Job(
        suite,
        tuple(plan.tasks[suite]),
        plan.conditions,
        plan.seeds_per_task(suite),
        settings,
        max_worlds // len(ARMS) * len(ARMS),
    )
    return job, policy


def _mismatch_map() -> dict:
    from corrector import teacher

    return {s.name: m.name for s, m in teacher.MISMATCHED_STAGE.items()}


def _canonical(value) -> str:
    """JSON text with sorted keys (tuples and lists alike), for comparing settings."""
    return json.dumps(value, sort_keys=True)


def _differences(name: str, have, want) -> list[str]:
    """'key: stored X, requested Y' lines of the leaves that differ (dotted keys)."""
    if isinstance(have, dict) and isinstance(want, dict):
        return [d for k in sorted(set(have) | set(want)) for d in _differences(f"{name}.{k}", have.get(k), want.get(k))]
    a, b = _canonical(have), _canonical(want)
    return [f"{name}: stored {a}, requested {b}"] if a != b else []


def check_folder(out: str, settings: dict) -> None:
    """run.ConfigError unless `out` is new, empty, or holds this command's settings."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise run.ConfigError(f"{out} is a file, not a folder; pass a folder path to --out")
    path = os.path.join(out, SETTINGS_NAME)
    if os.path.exists(path):
        try:
            with open(path) as f:
                have = json.load(f)
        except (OSError, ValueError) as e:
            raise run.ConfigError(
                f"{path} is not readable JSON ({e}); move the folder away or use a new --out"
            ) from None
        diff = [
            line for k in sorted(set(have) | set(settings)) for line in _differences(k, have.get(k), settings.get(k))
        ]
        if diff:
            raise run.ConfigError(
                f"{out} holds a directive table of other settings; these differ:\n  "
                + "\n  ".join(diff)
                + "\nuse a new --out folder, or rerun with the stored settings to resume"
            )
    elif os.path.isdir(out) and set(os.listdir(out)) - {store_mod.LOCK_NAME}:
        raise run.ConfigError(
            f"{out} exists and is not an eval.directives folder (no {SETTINGS_NAME}); use a new --out"
        )


def _task_path(out: str, task: int) -> str:
    return os.path.join(out, TASKS_DIR, f"task_{task}.json")


def load_task(path: str, job: Job, task: int) -> list[dict]:
    """A finished task's records; run.ConfigError if the file is not this command's task."""
    try:
        with open(path) as f:
            data = json.load(f)
        records = data["records"]
        same = _canonical(data["settings"]) == _canonical(job.settings) and data["task"] == task
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise run.ConfigError(f"{path} is not a readable task file ({e}); delete it to rerun task {task}") from None
    want = sorted((a, c, s) for a, c, s in job.keys())
    have = sorted((r["arm"], r["condition"], r["seed"]) for r in records) if same else None
    if have != want:
        raise run.ConfigError(f"{path} does not hold task {task}'s episodes of these settings; delete it to rerun")
    return records


def _run(args, job: Job, policy, after_task) -> int:
    from tqdm import tqdm

    t0 = time.time()
    os.makedirs(os.path.join(args.out, TASKS_DIR), exist_ok=True)
    if not os.path.exists(os.path.join(args.out, SETTINGS_NAME)):
        cli.write_json(os.path.join(args.out, SETTINGS_NAME), job.settings)
    cfg, pcfg = run.loop_config(job.settings, job.suite), run.perturb_config(job.settings)
    records, ran, reused, failed = [], 0, 0, {}
    with tqdm(total=job.total(), unit="ep", desc="eval.directives", dynamic_ncols=True) as bar:
        for task in job.tasks:
            path = _task_path(args.out, task)
            if os.path.exists(path):
                recs = load_task(path, job, task)
                records += recs
                reused += 1
                bar.update(len(recs))
                continue
            recs = _run_task(job, policy, task, cfg, pcfg, bar)
            ran += len(recs)
            errors = [r["policy_error"] for r in recs if r["policy_error"] is not None]
            if errors:
                failed[task] = (len(errors), errors[0])
                continue
            cli.write_json(path, {"settings": job.settings, "task": task, "records": recs})
            records += recs
            if after_task is not None:
                after_task(task)
    complete = not failed
    done = [t for t in job.tasks if t not in failed]
    tab, acc = write_table(args.out, job.settings, job.suite, done, records, complete)
    if failed:
        first = next(iter(failed.values()))[1]
        print(
            f"warning: the policy failed in {sum(n for n, _ in failed.values())} episodes of task(s) "
            f"{', '.join(map(str, failed))} (first error: {first}); those tasks were not written: fix the "
            "policy (server) and rerun the same command to run them",
            file=sys.stderr,
        )
    row = tab["failed"][ALL]
    cli.emit(
        {
            "out": args.out,
            "suite": job.suite,
            "tasks": list(job.tasks),
            "conditions": list(job.conditions),
            "episodes_per_condition": job.settings["episodes_per_condition"],
            "episodes": len(records),
            "episodes_run": ran,
            "tasks_reused": reused,
            "complete": complete,
            "failed_states": row["states"],
            "matched": row["matched"]["rate"],
            "mismatched": row["mismatched"]["rate"],
            "matched_gain": row["matched_gain"]["points"],
            "mismatched_gain": row["mismatched_gain"]["points"],
            "passes": acc["passes"],
            "seconds": round(time.time() - t0, 1),
        }
    )
    return 0 if complete else cli.EXIT_INCOMPLETE


def write_table(
    out: str, settings: dict, suite: str, done: list[int], records: list[dict], complete: bool
) -> tuple[dict, dict]:
    """The table over `records` (the tasks `done`; `complete`: every task of the settings) into
    OUT/directives.json and OUT/directives.md (atomic writes), printed; -> (table, acceptance)."""
    tab = table(records, settings["conditions"])
    acc = acceptance(tab)
    md = markdown(tab, acc, f"Directive gain: {suite}, tasks {','.join(map(str, done))}, policy {settings['policy']}")
    cli.write_json(
        os.path.join(out, JSON_NAME),
        {
            "settings": settings,
            "complete": complete,
            "tasks_done": done,
            "table": tab,
            "acceptance": acc,
            "records": records,
        },
    )
    tmp = os.path.join(out, MD_NAME + ".tmp")
    with open(tmp, "w") as f:
        f.write(md)
    os.replace(tmp, os.path.join(out, MD_NAME))
    print(md)
    return tab, acc


def _task_ids(settings: dict, suite: str) -> list[int]:
    """The tasks a folder's settings name (its --tasks text, "all" included)."""
    spec = None if settings["tasks"] == "all" else str(settings["tasks"])
    return suites_mod.task_list(settings.get("scenes", "primitive"), suite, spec)


def merge(out: str, folders: list[str]) -> dict:
    """Pool eval.directives folders run side by side (e.g. one per task: `--tasks 3
    --episodes-per-condition 8`, `--tasks 7 ...`) into `out`, as one run of their tasks would have
    written it: `out` bound to the union of their tasks and the seeds per task times its size
    (`eval.store.pooled_tasks`: each folder must give its tasks the same seeds), their finished
    task files copied, the table over all their records written. Settings that differ otherwise, a
    folder that is not one, or a task two folders hold with different records: run.ConfigError,
    nothing written. A later `eval.directives` of the union's command into `out` reuses every
    task it holds. -> the summary line's fields."""
    if not folders:
        raise run.ConfigError("merge takes the folders to pool after OUT")
    settings = {}
    for folder in folders:
        path = os.path.join(folder, SETTINGS_NAME)
        try:
            with open(path) as f:
                settings[folder] = json.load(f)
        except (OSError, ValueError) as e:
            raise run.ConfigError(f"{path} is not readable ({e}); pass eval.directives output folders") from None
    try:
        pooled = store_mod.pooled_tasks(settings)
    except store_mod.ProtocolMismatch as e:
        raise run.ConfigError(str(e)) from None
    first = folders[0]
    free = ("tasks", "episodes_per_condition")
    for folder in folders[1:]:
        a, b = settings[first], settings[folder]
        diff = [line for k in sorted(set(a) | set(b)) if k not in free for line in _differences(k, a.get(k), b.get(k))]
        if diff:
            raise run.ConfigError(f"{folder} ran other settings than {first}:\n  " + "\n  ".join(diff))
    merged = {**settings[first], **pooled}
    suite = merged["suite"]
    held: dict[int, list] = {}
    for folder in folders:
        tasks_dir = os.path.join(folder, TASKS_DIR)
        for name in sorted(os.listdir(tasks_dir)) if os.path.isdir(tasks_dir) else []:
            path = os.path.join(tasks_dir, name)
            try:
                with open(path) as f:
                    data = json.load(f)
                task, records = int(data["task"]), data["records"]
                mine = _canonical(data["settings"]) == _canonical(settings[folder])
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise run.ConfigError(f"{path} is not a readable task file ({e})") from None
            if not mine:
                raise run.ConfigError(f"{path} was written under other settings than its folder's {SETTINGS_NAME}")
            if task in held and _canonical(held[task]) != _canonical(records):
                raise run.ConfigError(f"two folders hold different records of task {task}; they were not run alike")
            held[task] = records
    check_folder(out, merged)
    with store_mod.writer_lock(out):
        os.makedirs(os.path.join(out, TASKS_DIR), exist_ok=True)
        cli.write_json(os.path.join(out, SETTINGS_NAME), merged)
        for task, records in sorted(held.items()):
            cli.write_json(_task_path(out, task), {"settings": merged, "task": task, "records": records})
        done = sorted(held)
        records = [r for t in done for r in held[t]]
        complete = done == sorted(_task_ids(merged, suite))
        tab, acc = write_table(out, merged, suite, done, records, complete)
    row = tab["failed"][ALL]
    return {
        "out": out,
        "suite": suite,
        "tasks": done,
        "episodes": len(records),
        "complete": complete,
        "failed_states": row["states"],
        "matched_gain": row["matched_gain"]["points"],
        "mismatched_gain": row["mismatched_gain"]["points"],
        "passes": acc["passes"],
    }


def _run_task(job: Job, policy, task: int, cfg, pcfg, bar) -> list[dict]:
    """Every (arm, condition, seed) of one task, in batches of whole triples; one timing line each."""
    size, chunks = task_batches(job.keys(), job.max_worlds)
    scenes = job.settings.get("scenes", "primitive")
    env = run.get_env(job.suite, task, size, scenes=scenes, init_states=job.settings.get("init_states", "libero"))
    out = []
    for keys in chunks:
        t0, shown, timing = time.time(), [0], {}

        def progress(finished, n, keys=keys, shown=shown):
            step = min(finished, len(keys)) - shown[0]
            if step > 0:
                bar.update(step)
                shown[0] += step

        out += run_batch(env, policy, job.suite, task, keys, cfg, pcfg, progress, timing)
        bar.update(len(keys) - shown[0])
        bar.write(run.batch_line(job.suite, task, len(keys), env.nworld, time.time() - t0, timing), file=sys.stderr)
    return out


if __name__ == "__main__":
    sys.exit(main())
