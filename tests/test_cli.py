"""The one command-line convention (`envs_mjx.cli`) and that every `python -m` entry point uses it."""

from __future__ import annotations

import pathlib
import re

import pytest

from envs_mjx import cli

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("envs_mjx", "corrector", "train", "eval")
# Scripts run by another interpreter (the original LIBERO's venv), which cannot import the project.
FOREIGN = {"envs_mjx/reference_worker.py"}


@cli.command
def _demo(argv=None) -> int:
    args = cli.parser("demo").parse_args(argv)
    del args
    return 0


def test_bad_input_is_one_line_and_exit_2(capsys):
    @cli.command
    def main(argv=None):
        with cli.bad_input():
            raise ValueError("--seeds must be >= 1, got 0")

    assert main([]) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err == "error: --seeds must be >= 1, got 0\n"


def test_fail_and_missing_files_are_bad_input(capsys):
    @cli.command
    def main(argv=None):
        with cli.bad_input():
            open("/nonexistent/results.sqlite")

    assert main([]) == 2 and "No such file" in capsys.readouterr().err
    assert cli.command(lambda argv: cli.fail("pass --out"))([]) == 2
    assert capsys.readouterr().err == "error: pass --out\n"


def test_a_bug_outside_validation_is_not_reported_as_bad_input():
    @cli.command
    def main(argv=None):
        raise ValueError("an internal bug")

    with pytest.raises(ValueError, match="internal bug"):
        main([])


def test_ctrl_c_is_one_line_and_exit_130(capsys):
    @cli.command
    def main(argv=None):
        raise KeyboardInterrupt

    assert main([]) == cli.EXIT_INTERRUPTED
    assert capsys.readouterr().err == "interrupted\n"


def test_argparse_exits_become_statuses(capsys):
    assert _demo(["--nope"]) == 2
    assert "unrecognized arguments: --nope" in capsys.readouterr().err
    assert _demo(["--help"]) == 0
    assert _demo([]) == 0


def test_emit_prints_one_json_line(capsys):
    cli.emit({"a": 1, "b": [1, 2]})
    assert capsys.readouterr().out == '{"a": 1, "b": [1, 2]}\n'


def entry_points() -> list[pathlib.Path]:
    """Every module of the project that runs as `python -m ...`."""
    return sorted(
        p
        for pkg in PACKAGES
        for p in (ROOT / pkg).rglob("*.py")
        if str(p.relative_to(ROOT)) not in FOREIGN
        and re.search(r'^if __name__ == "__main__":', p.read_text(), flags=re.M)
    )


def test_every_command_uses_the_convention():
    found = entry_points()
    assert len(found) >= 10
    for path in found:
        text = path.read_text()
        assert "@cli.command" in text, f"{path.relative_to(ROOT)}: main() lacks @cli.command"
        assert "argparse.ArgumentParser(" not in text, f"{path.relative_to(ROOT)}: build the parser with cli.parser"
        assert 'print(f"error:' not in text, f"{path.relative_to(ROOT)}: report bad input with cli.fail / cli.bad_input"
