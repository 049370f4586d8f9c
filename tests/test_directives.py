"""eval.directives: the mismatch map and RuleMonitor's routing (no env); the table's arithmetic and
the acceptance rule on hand-made records; bad input exits 2 before anything is built or written; a
folder of other settings is refused naming what differs. On CPU (slow, one compiled env): a small
run killed after its task resumes without rerunning it; its `none` records are eval.run's no_assist
records of the same seeds, its matched arm triggers as eval.run's rule_prompt episodes, and its
mismatched arm triggers where the matched one does, with the mismatched stage."""

import json
import os
import types

import jax.numpy as jnp
import numpy as np
import pytest

from corrector import gate, prompts, teacher
from corrector.stages import Stage
from envs_mjx import cli
from eval import directives, run, store

# 20 steps hold the target shift (steps 5..20) and a Rule + Prompt trigger, recovery cut to 10
# (tests/test_eval_run.py's settings), 6 worlds per batch.
PROTOCOL = ["--tasks", "0", "--conditions", "target_shift", "--max-steps", "20", "--recovery-budget", "10",
            "--max-worlds", "6"]  # fmt: skip
# 1 task x 1 condition x 2 seeds x 3 arms = 6 worlds in one batch.
SMALL = ["--suite", "libero_object", "--episodes-per-condition", "2", *PROTOCOL]
# eval.run's grid of the same task, condition and protocol, seeds 0..2 x (no_assist, rule_prompt):
# also 6 worlds, so it runs on the env the directive run compiled.
EVAL_RUN = ["--suites", "libero_object", "--configs", "no_assist,rule_prompt", "--episodes-per-condition", "3",
            *PROTOCOL]  # fmt: skip


class Killed(Exception):
    pass


def last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


# --- the mismatch map ----------------------------------------------------------------------------
def test_the_mismatch_map_sends_pick_side_stages_to_place_and_carry_side_to_align():
    m = teacher.MISMATCHED_STAGE
    assert {s: m[s] for s in (Stage.APPROACH, Stage.ALIGN, Stage.GRASP)} == dict.fromkeys(
        (Stage.APPROACH, Stage.ALIGN, Stage.GRASP), Stage.PLACE
    )
    assert m[Stage.MOVE] == m[Stage.PLACE] == Stage.ALIGN
    assert m[Stage.UNKNOWN_FAILURE] == Stage.UNKNOWN_FAILURE
    assert set(m) == set(prompts.DIRECTIVES)  # every stage with a directive is mapped to one with a directive
    rec = lambda s: prompts.RecoveryRecord(s, "alphabet soup", "basket")  # noqa: E731
    for s, x in m.items():
        if s != Stage.UNKNOWN_FAILURE:
            assert prompts.directive(rec(x)) != prompts.directive(rec(s))


def _fake_env(n: int):
    """What RuleMonitor reads of an env before its first step: a pick-and-place scene."""
    scene = types.SimpleNamespace(
        target="alphabet_soup_1", movable=["alphabet_soup_1"], goal="basket_1", goal_owner=None
    )
    return types.SimpleNamespace(scene=scene, nworld=n)


def test_a_mismatched_rule_monitor_triggers_alike_and_routes_to_the_mismatched_stage():
    routes = [Stage.APPROACH, Stage.ALIGN, Stage.GRASP, Stage.MOVE, Stage.PLACE, Stage.UNKNOWN_FAILURE]
    n = len(routes)
    env = _fake_env(n)
    risk = jnp.array([1.0, 1.0, 1.0, 1.0, 1.0, 0.0])  # the last world's alarm is off: it never triggers
    out = teacher.TeacherOutput(
        stage=jnp.zeros(n, jnp.int32),
        failure=jnp.zeros(n, jnp.int32),
        recovery_stage=jnp.asarray(routes, jnp.int32),
        risk=risk,
        route_stage=jnp.asarray(routes, jnp.int32),
    )
    seen = {}
    for mismatch in (False, True):
        mon = teacher.RuleMonitor(env, mismatch=mismatch)
        mon.gate, mon.out = gate.init(n), out
        mon.failures = np.full(n, int(teacher.Failure.TARGET_MOVED), np.int32)
        seen[mismatch] = [mon(env, None, t) for t in range(gate.GateConfig().k)]
    assert teacher.RuleMonitor(env).mismatch is False  # the default is Rule + Prompt as before
    for (trig, route, ctx), (trig_x, route_x, ctx_x) in zip(seen[False], seen[True]):
        np.testing.assert_array_equal(trig, trig_x)  # the same gate, the same times
        np.testing.assert_array_equal(route_x, [teacher.MISMATCHED_STAGE[Stage(int(r))] for r in route])
        for c, cx in zip(ctx, ctx_x):
            assert (c is None) == (cx is None)
    trig, route, ctx = seen[False][-1]
    trig_x, route_x, ctx_x = seen[True][-1]
    assert trig.tolist() == [True] * 5 + [False]  # k samples of p = 1 fire
    assert route.tolist() == [int(s) for s in routes]
    assert [c.stage for c in ctx[:5]] == routes[:5]
    assert [c.stage for c in ctx_x[:5]] == [Stage.PLACE] * 3 + [Stage.ALIGN] * 2
    assert all(c.failure == "target_moved" and (c.object, c.goal) == ("alphabet soup", "basket") for c in ctx_x[:5])
    assert prompts.directive(ctx_x[0]) == "find the basket where it is now and place the alphabet soup there."
    assert prompts.directive(ctx_x[3]).startswith("line the open gripper up with the alphabet soup")


# --- the table -----------------------------------------------------------------------------------
# (task, seed, condition): (none, matched, mismatched) success.
STATES = {
    (0, 0, "target_shift"): (False, True, False),
    (0, 1, "target_shift"): (False, True, True),
    (0, 0, "combined"): (False, False, False),
    (0, 1, "combined"): (True, True, False),
    (1, 0, "target_shift"): (True, True, True),
    (1, 0, "combined"): (False, True, False),
}


def _records(states: dict) -> list[dict]:
    return [
        {"task": t, "seed": s, "condition": c, "arm": arm, "success": ok}
        for (t, s, c), oks in states.items()
        for arm, ok in zip(directives.ARMS, oks)
    ]


def test_the_table_counts_the_failed_states_and_all_states_by_hand():
    recs = _records(STATES) + [{"task": 1, "seed": 1, "condition": "combined", "arm": "none", "success": False}]
    tab = directives.table(recs, ["target_shift", "combined"], n_resamples=200)  # the lone none: no state
    assert tab["scopes"] == ["target_shift", "combined", "all"]

    def rates(block):
        return (
            block["states"],
            *(round(block[a]["rate"], 1) for a in directives.ARMS),
            *(round(block[g]["points"], 1) for g in directives.GAINS),
        )

    f, a = tab["failed"], tab["all"]
    # failed states: target shift (0,0), (0,1): matched 2/2, mismatched 1/2; combined (0,0), (1,0):
    # matched 1/2, mismatched 0/2; pooled 4 states: 3/4 and 1/4.
    assert rates(f["target_shift"]) == (2, 0.0, 100.0, 50.0, 100.0, 50.0, 50.0)
    assert rates(f["combined"]) == (2, 0.0, 50.0, 0.0, 50.0, 0.0, 50.0)
    assert rates(f["all"]) == (4, 0.0, 75.0, 25.0, 75.0, 25.0, 50.0)
    assert f["all"]["matched"]["successes"] == 3 and f["all"]["none"]["successes"] == 0
    # all states: target shift none 1/3, matched 3/3, mismatched 2/3; combined 1/3, 2/3, 0/3.
    assert rates(a["target_shift"]) == (3, 33.3, 100.0, 66.7, 66.7, 33.3, 33.3)
    assert rates(a["combined"]) == (3, 33.3, 66.7, 0.0, 33.3, -33.3, 66.7)
    assert rates(a["all"]) == (6, 33.3, 83.3, 33.3, 50.0, 0.0, 50.0)
    for part in (f, a):
        for block in part.values():
            for key in (*directives.ARMS, *directives.GAINS):
                c = block[key]
                est = c["rate"] if "rate" in c else c["points"]
                assert c["low"] - 1e-9 <= est <= c["high"] + 1e-9
    assert f["all"]["none"]["low"] == f["all"]["none"]["high"] == 0.0  # none never succeeds there


def test_intervals_resample_whole_task_seeds():
    """All states of one (task, seed): every resample draws that one cluster, so the interval is the
    estimate; per state it would not be."""
    one = {k: v for k, v in STATES.items() if k[:2] == (0, 0)} | {(0, 0, "goal_shift"): (False, True, True)}
    tab = directives.table(_records(one), ["target_shift", "combined", "goal_shift"], n_resamples=200)
    m = tab["failed"]["all"]["matched"]
    assert tab["failed"]["all"]["states"] == 3 and m["rate"] == pytest.approx(200 / 3)
    assert m["low"] == m["high"] == pytest.approx(200 / 3)


def test_the_acceptance_rule():
    acc = directives.acceptance(directives.table(_records(STATES), ["target_shift", "combined"], n_resamples=50))
    assert acc["states"] == 4 and acc["matched_gain"] == 75.0 and acc["mismatched_gain"] == 25.0
    assert not acc["passes"]  # the mismatched directive gains 25 >= 15 points as well
    fixed = {**STATES, (0, 1, "target_shift"): (False, True, False)}
    acc = directives.acceptance(directives.table(_records(fixed), ["target_shift", "combined"], n_resamples=50))
    assert (acc["matched_gain"], acc["mismatched_gain"], acc["passes"]) == (75.0, 0.0, True)
    weak = {k: (n, n, x) for k, (n, m, x) in fixed.items()}  # matched no better than none
    assert not directives.acceptance(directives.table(_records(weak), ["combined"], n_resamples=50))["passes"]
    solved = {k: (True, True, True) for k in STATES}  # no failed state: nothing to accept
    acc = directives.acceptance(directives.table(_records(solved), ["target_shift"], n_resamples=50))
    assert acc["states"] == 0 and acc["matched_gain"] is None and not acc["passes"]
    md = directives.markdown(directives.table(_records(solved), ["target_shift"], n_resamples=50), acc, "t")
    assert "| Target shift | 0 | - | - | - | - | - |" in md and "does not pass" in md


# --- bad input and other settings ----------------------------------------------------------------
@pytest.mark.parametrize(
    "extra, message",
    [
        (["--conditions", "target_shift,earthquake"], "unknown perturbation condition 'earthquake'"),
        (["--tasks", "0,1", "--episodes-per-condition", "3"], "pass a multiple of 2"),
        (["--suite", "libero_nope"], "unknown suite 'libero_nope'"),
        (["--suite", ""], "no suite given; pass --suite"),
        (["--suite", "libero_object,libero_spatial"], "--suite takes one suite"),
        (["--tasks", "12"], "libero_object has tasks 0..9"),
        (["--max-worlds", "2"], "--max-worlds must be >= 3"),
        (["--max-steps", "0"], "must be >= 1"),
        (["--init-states", "sampled"], "takes --scenes libero"),
        (["--policy", "scripted:notice_prob=2"], "notice_prob must be in [0, 1]"),
    ],
)
def test_bad_input_exits_2_before_building_anything(no_envs, tmp_path, monkeypatch, capsys, extra, message):
    out = tmp_path / "never"
    assert directives.main(["--out", str(out)] + extra) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err, err
    assert not out.exists()


def _prepared(argv):
    ap = cli.parser(None)
    directives.add_arguments(ap)
    job, _ = directives.prepare(ap.parse_args(argv))
    return job


def test_a_folder_of_other_settings_is_refused_naming_what_differs(no_envs, tmp_path, monkeypatch, capsys):
    out = tmp_path / "other"
    out.mkdir()
    settings = _prepared(SMALL[:-4] + ["--max-steps", "30", "--recovery-budget", "10"]).settings
    cli.write_json(str(out / directives.SETTINGS_NAME), settings)
    before = (out / directives.SETTINGS_NAME).read_bytes()
    assert directives.main(SMALL + ["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "other settings" in err and "loop.max_steps: stored 30, requested 20" in err and "new --out" in err
    assert "recovery_budget" not in err and "conditions" not in err  # only what differs is named
    assert os.listdir(out) == [directives.SETTINGS_NAME] and (out / directives.SETTINGS_NAME).read_bytes() == before
    assert directives.main(SMALL[:-4] + ["--conditions", "combined", "--out", str(out)]) == 2  # other conditions
    assert 'conditions: stored ["target_shift"], requested ["combined"]' in capsys.readouterr().err
    foreign = tmp_path / "foreign"  # a folder of something else
    foreign.mkdir()
    (foreign / "results.sqlite").write_bytes(b"")
    assert directives.main(SMALL + ["--out", str(foreign)]) == 2
    assert "is not an eval.directives folder" in capsys.readouterr().err
    afile = tmp_path / "afile"
    afile.write_bytes(b"x")
    assert directives.main(SMALL + ["--out", str(afile)]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err and afile.read_bytes() == b"x"


def test_episode_ids_are_eval_runs_and_distinct():
    conditions, seeds = ("target_shift", "combined"), (0, run.SEED_SPAN - 1)
    ids = [directives.episode_id(3, arm, c, s) for arm in directives.ARMS for c in conditions for s in seeds]
    assert len(set(ids)) == len(ids)
    assert directives.episode_id(3, "none", "combined", 7) == run.episode_id(3, "no_assist", "combined", 7)
    assert directives.episode_id(3, "matched", "combined", 7) == run.episode_id(3, "rule_prompt", "combined", 7)
    assert min(i for i in ids if i >= directives.MISMATCHED_IDS) > run.PAD_EPISODE + run.GPU_MAX_WORLDS * 8


def test_batches_keep_the_arms_of_a_seed_together():
    keys = [(a, c, s) for c in ("target_shift", "combined") for s in range(5) for a in directives.ARMS]
    size, chunks = directives.task_batches(keys, 8)  # 8 worlds: 2 triples a batch
    assert size == 6 and [k for ch in chunks for k in ch] == keys
    assert all(len(ch) % 3 == 0 and [k[0] for k in ch[:3]] == list(directives.ARMS) for ch in chunks)


# --- a small run on CPU --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def killed_run(tmp_path_factory):
    """The small run killed right after its only task was written."""
    out = str(tmp_path_factory.mktemp("directives") / "out")

    def kill(task):
        raise Killed(task)

    with pytest.raises(Killed):
        directives.main(SMALL + ["--out", out], after_task=kill)
    return out


@pytest.fixture(scope="module")
def resumed(killed_run):
    """(out, the summary line) of the rerun that finishes the killed run."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert directives.main(SMALL + ["--out", killed_run]) == 0
    return killed_run, json.loads(buf.getvalue().strip().splitlines()[-1])


@pytest.mark.slow
def test_a_killed_run_resumes_without_rerunning_its_task(killed_run, resumed, capsys):
    out, summary = resumed
    task_file = os.path.join(out, directives.TASKS_DIR, "task_0.json")
    with open(task_file) as f:
        stored = json.load(f)["records"]
    assert summary["episodes_run"] == 0 and summary["tasks_reused"] == 1 and summary["episodes"] == 6
    with open(os.path.join(out, directives.JSON_NAME)) as f:
        result = json.load(f)
    assert result["records"] == stored and result["complete"]
    assert result["settings"]["mismatched_stage"] == {
        "APPROACH": "PLACE",
        "ALIGN": "PLACE",
        "GRASP": "PLACE",
        "MOVE": "ALIGN",
        "PLACE": "ALIGN",
        "UNKNOWN_FAILURE": "UNKNOWN_FAILURE",
    }
    assert result["acceptance"]["passes"] == summary["passes"]
    assert sorted((r["arm"], r["seed"]) for r in stored) == sorted((a, s) for a in directives.ARMS for s in (0, 1))
    with open(os.path.join(out, directives.MD_NAME)) as f:
        md = f.read()
    assert "| Target shift | 2 |" in md and "Acceptance" in md
    assert directives.main(SMALL + ["--out", out]) == 0  # again: nothing to do, the same result
    assert last_json(capsys)["episodes_run"] == 0
    with open(os.path.join(out, directives.JSON_NAME)) as f:
        assert json.load(f) == result


@pytest.mark.slow
def test_the_arms_are_eval_runs_episodes_and_the_mismatched_one_triggers_alike(resumed, tmp_path):
    out, _ = resumed
    with open(os.path.join(out, directives.JSON_NAME)) as f:
        recs = {(r["arm"], r["seed"]): r for r in json.load(f)["records"]}
    assert run.main(EVAL_RUN + ["--out", str(tmp_path / "eval_run")]) == 0
    with store.Store.open(str(tmp_path / "eval_run")) as s:
        base = {(r["config"], r["seed"]): r for r in s.records()}
    fields = ("success", "steps", "perturbation", "triggers", "recovery_actions", "episode", "onsets")
    for seed in (0, 1):
        none, matched, mism = (recs[(a, seed)] for a in directives.ARMS)
        assert {f: none[f] for f in fields} == {f: base[("no_assist", seed)][f] for f in fields}
        assert none["triggers"] == [] and none["perturbation"]["target_shift"]["outcome"] == "applied"
        rp = base[("rule_prompt", seed)]
        assert matched["episode"] == rp["episode"] and matched["triggers"] == rp["triggers"]
        assert matched["triggers"], "the target shift should trigger Rule + Prompt within 20 steps"
        # The mismatched arm runs the matched one's course until its first trigger, which fires at
        # the same step for the same failure with the mismatched stage.
        first, first_x = matched["triggers"][0], mism["triggers"][0]
        assert first_x == {**first, "stage": teacher.MISMATCHED_STAGE[Stage[first["stage"]]].name}
        assert first_x["stage"] != first["stage"]
        cut = first["step"]
        assert [s for s in mism["onsets"] if s <= cut] == [s for s in matched["onsets"] if s <= cut]
        assert [s for s in matched["onsets"] if s < cut] == [s for s in none["onsets"] if s < cut]
        assert mism["perturbation"] == none["perturbation"]


def _task_folder(path, tasks: str, seeds: int, fail_seed: int | None = None) -> str:
    """An eval.directives folder of `tasks` (one task file each, records made by hand: every arm
    fails at seed 0 but the matched one, which succeeds; `fail_seed` flips that)."""
    argv = ["--suite", "libero_object", "--episodes-per-condition", str(seeds * len(tasks.split(",")))]
    argv += ["--tasks", tasks, *PROTOCOL[2:]]
    job = _prepared(argv)
    os.makedirs(path / directives.TASKS_DIR)
    cli.write_json(str(path / directives.SETTINGS_NAME), job.settings)
    for task in job.tasks:
        recs = [
            {"task": task, "arm": arm, "condition": c, "seed": s, "success": arm == "matched" and s != fail_seed}
            for arm, c, s in job.keys()
        ]
        cli.write_json(
            directives._task_path(str(path), task), {"settings": job.settings, "task": task, "records": recs}
        )
    return str(path)


def test_folders_of_one_task_each_merge_into_the_table_of_both(no_envs, tmp_path, capsys):
    """`eval.directives merge OUT A B` over one folder per task gives the folder one run of both
    tasks would write (settings bound to tasks "0,1", 4 episodes per condition; the table over both
    tasks' records), which that run's command then reuses without running anything; other seed
    counts, other settings or two different records of one task are refused, nothing written."""
    a = _task_folder(tmp_path / "t0", "0", 2)
    b = _task_folder(tmp_path / "t1", "1", 2)
    out = tmp_path / "both"
    assert directives.main(["merge", str(out), a, b]) == 0
    summary = last_json(capsys)
    assert summary["tasks"] == [0, 1] and summary["episodes"] == 12 and summary["complete"]
    with open(out / directives.JSON_NAME) as f:
        result = json.load(f)
    assert result["settings"]["tasks"] == "0,1" and result["settings"]["episodes_per_condition"] == 4
    failed = result["table"]["failed"][directives.ALL]
    assert failed["states"] == 4 and failed["matched"]["rate"] == 100.0 and failed["mismatched"]["rate"] == 0.0
    both = ["--suite", "libero_object", "--episodes-per-condition", "4", "--tasks", "0,1", *PROTOCOL[2:]]
    assert directives.main(both + ["--out", str(out)]) == 0  # reuses both tasks: no env is built (no_envs)
    again = last_json(capsys)
    assert again["episodes_run"] == 0 and again["tasks_reused"] == 2 and again["failed_states"] == 4

    three = _task_folder(tmp_path / "t2", "2", 3)
    assert directives.main(["merge", str(tmp_path / "x"), a, three]) == 2
    assert "seeds per task" in capsys.readouterr().err
    longer = tmp_path / "long"
    _task_folder(longer, "2", 2)
    with open(longer / directives.SETTINGS_NAME) as f:
        other = json.load(f)
    other["loop"]["recovery_budget"] = 50
    cli.write_json(str(longer / directives.SETTINGS_NAME), other)
    assert directives.main(["merge", str(tmp_path / "y"), a, str(longer)]) == 2
    assert "recovery_budget" in capsys.readouterr().err
    clash = _task_folder(tmp_path / "clash", "0", 2, fail_seed=0)
    assert directives.main(["merge", str(tmp_path / "z"), a, clash]) == 2
    assert "different records of task 0" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in ("x", "y", "z"))
