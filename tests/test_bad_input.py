"""Bad input to every command: one line on stderr naming the file or flag, exit 2, nothing lost.

Each case runs the command's `main` in-process (the commands validate before they build anything,
so none of these compiles a scene)."""

from __future__ import annotations

import importlib
import json
import os
import shutil

import pytest

from eval import store as store_mod

NOT_UTF8 = b"(define (problem LIBERO_Tabletop_Manipulation)\n \xff\xfe\n)"


def corrupt_store(folder, content: bytes) -> str:
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, store_mod.FILENAME), "wb") as f:
        f.write(content)
    return str(folder)


@pytest.fixture(autouse=True, scope="module")
def _libero_data():
    """LIBERO's task files fetched before any case counts stderr lines: on a fresh cache the first
    command to read them prints the fetch's progress lines too (pytest-xdist decides which)."""
    from envs_mjx import libero_data

    libero_data.data_dir()


def run(module: str, argv: list[str], capsys) -> tuple[int, str]:
    code = importlib.import_module(module).main(argv)
    return code, capsys.readouterr().err


CASES = [
    # (module, argv built from tmp_path, what the message must say)
    ("envs_mjx.bddl", lambda p: [str(p / "x.bddl")], "is neither a file nor SUITE/NAME"),
    ("envs_mjx.bddl", lambda p: [_write(p / "bad.bddl", NOT_UTF8)], "not UTF-8 text"),
    ("envs_mjx.bddl", lambda p: [_write(p / "bad.bddl", b"(define (problem x)")], "expected ')'"),
    ("envs_mjx.bddl", lambda p: ["libero_nowhere/task"], "neither a file nor SUITE/NAME"),
    ("envs_mjx.suites", lambda p: ["--bogus"], "unrecognized arguments"),
    ("envs_mjx.sheet", lambda p: ["--suite", "libero_nowhere", "--out", str(p / "s.png")], "unknown suite"),
    ("envs_mjx.precompile", lambda p: ["--arch", "7"], "compute capability"),
    ("eval.store", lambda p: ["merge", str(p / "all"), str(p / "missing")], "no results.sqlite"),
    ("eval.store", lambda p: ["merge", str(p / "all"), corrupt_store(p / "zero", b"")], "is empty (0 bytes)"),
    ("eval.store", lambda p: ["merge", str(p / "all"), corrupt_store(p / "junk", b"x" * 100)], "not an SQLite"),
    ("eval.report", lambda p: [corrupt_store(p / "zero", b"")], "is empty (0 bytes)"),
    ("eval.report", lambda p: [str(p / "missing")], "no results.sqlite"),
    ("eval.report", lambda p: [corrupt_store(p / "junk", b"y" * 100)], "not an SQLite"),
    ("eval.run", lambda p: ["--out", _write(p / "afile", b"x")], "is a file, not a results folder"),
    ("eval.run", lambda p: ["--out", corrupt_store(p / "zero", b"")], "is empty (0 bytes)"),
    ("eval.run", lambda p: ["--out", corrupt_store(p / "junk", b"z" * 100)], "not an SQLite"),
    ("eval.run", lambda p: ["--out", str(p / "r"), "--policy", "scripted:notice_prob=abc"], "notice_prob"),
    ("eval.run", lambda p: ["--out", str(p / "r"), "--max-policy-errors", "-1"], "--max-policy-errors"),
    ("eval.run", lambda p: ["--out", str(p / "r"), "--suites", "libero_nowhere"], "libero_nowhere"),
    (
        "eval.run",
        lambda p: ["--configs", "learned_prompt", "--verifier", _evil_checkpoint(p), "--out", str(p / "r")],
        "--allow-module somepkg.evil",
    ),
    ("eval.run", lambda p: ["--allow-module", "nope.mod", "--out", str(p / "r")], "--allow-module nope.mod"),
    ("train.collect", lambda p: ["--out", _write(p / "afile", b"x")], "is a file"),
    ("train.collect", lambda p: ["--out", _manifest(p / "c", b"{not json")], "not a readable collection manifest"),
    ("train.collect", lambda p: ["--out", str(p / "c"), "--policy", "scripted:horizon=abc"], "horizon"),
    ("train.collect", lambda p: ["--scenes", "libero", "--suite", "libero_nowhere", "--out", str(p / "c")], "LIBERO's"),
    ("train.collect", lambda p: ["--out", str(p / "c"), "--episodes", "7"], "does not spread evenly"),
    ("eval.expert", lambda p: ["--seeds", "0"], "--seeds must be >= 1"),
    ("eval.expert", lambda p: ["--tasks", "12"], "tasks 0..9"),
    ("eval.expert", lambda p: ["--scenes", "libero", "--condition", "action_noise"], "clean condition only"),
    ("eval.expert", lambda p: ["--scenes", "libero", "--init-states", "49:52"], "initial states 0..49"),
    ("eval.expert", lambda p: ["--scenes", "libero", "--suite", "libero_nowhere"], "unknown suite"),
    (
        "eval.run",
        lambda p: ["--scenes", "libero", "--suites", "libero_nowhere", "--out", str(p / "r")],
        "LIBERO's suites",
    ),
    ("eval.run", lambda p: ["--init-states", "sampled", "--out", str(p / "r")], "takes --scenes libero"),
    ("train.collect", lambda p: ["--init-states", "sampled", "--out", str(p / "c")], "takes --scenes libero"),
    ("eval.noassist", lambda p: ["--arm-kp-scale", "-1"], "--arm-kp-scale"),
    ("eval.noassist", lambda p: ["--policy", "nope"], "unknown policy 'nope'"),
    ("train.verifier", lambda p: ["--data", str(p / "missing"), "--out", str(p / "r")], "missing"),
    ("eval.bench", lambda p: ["verifier", "--batch", "0"], "--batch and --calls must be >= 1"),
    ("eval.bench", lambda p: ["env", "--worlds", "many"], "--worlds"),
    ("envs_mjx.libero_data", lambda p: ["--bogus"], "unrecognized arguments"),
    ("envs_mjx.reference", lambda p: ["--suite", "libero_object", "--task", "12", "--save-xml", str(p)], "tasks 0..9"),
    ("envs_mjx.crosscheck", lambda p: ["--suite", "libero_object"], "say which check"),
    ("envs_mjx.crosscheck", lambda p: ["--suite", "libero_object", "--expert-actions", str(p / "no")], "not a folder"),
    ("envs_mjx.crosscheck", lambda p: ["--suite", "libero_object", "--expert-actions", str(p)], "--save-actions"),
    ("corrector.policy.server", lambda p: ["--port", "99999"], "--port"),
    ("corrector.policy.server", lambda p: ["--policy", "nope"], "unknown policy 'nope'"),
    ("corrector.policy.server", lambda p: ["--policy", "scripted", "--policy-arg", "horizon=abc"], "horizon"),
    ("corrector.policy.server", lambda p: ["--policy", "noop", "--policy-arg", "hz=3"], "takes no argument 'hz'"),
    ("corrector.policy.server", lambda p: ["--max-frame-bytes", "0"], "--max-frame-bytes"),
]


def _evil_checkpoint(root) -> str:
    """A copy of a shipped checkpoint whose verifier.json names a module no one allowed."""
    src = os.path.join(os.path.dirname(__file__), "..", "docs", "results", "verifiers", "object", "checkpoint")
    dst = root / "evil"
    shutil.copytree(src, dst)
    meta = json.loads((dst / "verifier.json").read_text())
    (dst / "verifier.json").write_text(json.dumps({**meta, "model": "somepkg.evil:gru"}))
    return str(dst)


def _manifest(folder, content: bytes) -> str:
    os.makedirs(folder, exist_ok=True)
    _write(folder / "manifest.json", content)
    return str(folder)


def _write(path, content: bytes) -> str:
    path.write_bytes(content)
    return str(path)


@pytest.mark.parametrize("module, argv, says", CASES, ids=[f"{m}-{i}" for i, (m, _, _) in enumerate(CASES)])
def test_bad_input_is_one_line_exit_2(module, argv, says, tmp_path, capsys):
    args = argv(tmp_path)
    before = {f: open(f, "rb").read() for f in _files(tmp_path)}
    code, err = run(module, args, capsys)
    assert code == 2, err
    assert says in err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if not line.startswith(("usage:", " "))]
    assert len(lines) == 1, err  # argparse adds its usage lines; ours are one line
    assert {f: open(f, "rb").read() for f in before} == before  # nothing the user had was changed


def _files(root) -> list[str]:
    return [os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs]


# Refused only after LIBERO's scene is read (its goal), so these need the assets.
LIBERO_CASES = [
    ("eval.run", ["--suites", "libero_goal", "--tasks", "7"], "no single pick-and-place goal"),
    ("eval.run", ["--suites", "libero_goal", "--tasks", "1", "--conditions", "goal_shift"], "holds static"),
    ("train.collect", ["--suite", "libero_goal", "--tasks", "0", "--episodes", "1"], "no single pick-and-place goal"),
]


@pytest.mark.needs_assets
@pytest.mark.parametrize("module, argv, says", LIBERO_CASES)
def test_libero_tasks_the_loop_cannot_run_are_refused(module, argv, says, tmp_path, capsys):
    code, err = run(module, ["--scenes", "libero", *argv, "--out", str(tmp_path / "r")], capsys)
    assert code == 2 and says in err and "Traceback" not in err, err
    assert not (tmp_path / "r").exists()  # refused before the output folder is made
