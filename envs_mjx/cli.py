"""The one command-line convention of every `python -m` entry point in this project.

It lives in `envs_mjx`, the bottom layer, so that every package can use it without importing
upward. A command is argparse with the module docstring as its help, and a `main(argv) -> int`
under `@cli.command`, which applies the error convention (so tests calling `main([...])` get the
exit status, never a traceback for bad input):

    @cli.command
    def main(argv=None) -> int:
        args = cli.parser(__doc__).parse_args(argv)
        with cli.bad_input():            # ValueError / FileNotFoundError here -> one line, exit 2
            grid = parse(args)
        ...
        cli.emit({"suite": ..., ...})    # the JSON line every command prints last
        return 0

    if __name__ == "__main__":
        sys.exit(main())

Exit codes: 0 done, 1 a failure while working (a bug: its traceback is printed), 2 bad input
(a flag, a file, a protocol mismatch: one line saying what was wrong and what to do; argparse's
own errors exit 2 as well), 3 incomplete (some work could not be done, e.g. episodes whose policy
failed: nothing of it was stored; rerun to retry it), 130 interrupted (Ctrl-C: one line, no
traceback).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import json
import os
import pathlib
import sys
from collections.abc import Callable, Iterator, Sequence

EXIT_BAD_INPUT = 2
EXIT_INCOMPLETE = 3  # ran, but some work could not be done (e.g. policy errors): rerun to retry it
EXIT_INTERRUPTED = 130  # 128 + SIGINT, the shell's convention


class UsageError(Exception):
    """Bad input from the command line or a file it names. The message says what was wrong and
    what to pass instead; `run` prints it as one line and exits 2."""


def parser(doc: str | None, prog: str | None = None) -> argparse.ArgumentParser:
    """An argument parser whose help is the module docstring, verbatim (examples keep their layout),
    named as the user typed the command (`python -m package.module`)."""
    if prog is None:
        spec = getattr(sys.modules.get("__main__"), "__spec__", None)
        prog = f"python -m {spec.name}" if spec is not None and spec.name else None
    return argparse.ArgumentParser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)


@contextlib.contextmanager
def bad_input(*kinds: type[BaseException]) -> Iterator[None]:
    """Turns the validation errors raised inside into `UsageError` (exit 2 with their message).

    Default kinds: ValueError and FileNotFoundError, which this project's validators raise with a
    message meant for the user. Wrap validation only, not the work itself, so that a bug deeper in
    never reads as bad input.
    """
    caught = kinds or (ValueError, FileNotFoundError)
    try:
        yield
    except UsageError:
        raise
    except caught as e:
        raise UsageError(str(e)) from e


def fail(message: str) -> None:
    """Stops the command for bad input: `message` says what was wrong and what to do."""
    raise UsageError(message)


def add_allow_module(ap: argparse.ArgumentParser) -> None:
    """`--allow-module PKG.MOD` (repeatable): the explicit opt-in to import the user's own modules
    (e.g. ones that register verifier variants). A checkpoint never imports code by itself."""
    ap.add_argument(
        "--allow-module",
        action="append",
        default=[],
        metavar="PKG.MOD",
        help="import this module of yours first (it registers a verifier variant a checkpoint names); "
        "repeatable; nothing is imported because a file names it",
    )


def import_allowed(modules: Sequence[str]) -> None:
    """Imports the `--allow-module` modules; UsageError naming one that cannot be imported."""
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError as e:
            fail(f"--allow-module {name}: cannot import it ({e}); pass a module on the Python path")


def write_json(path: str, obj) -> None:
    """Writes ``obj`` as JSON to ``path`` atomically (a temporary file, then a rename): a killed
    writer leaves the old file or the new one, never half of one."""
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def save_npy(path: str | os.PathLike, array) -> None:
    """Writes ``array`` as ``.npy`` to ``path`` atomically (a hidden partial file, then a rename)."""
    import numpy as np

    path = pathlib.Path(path)
    partial = path.with_name(f".{path.stem}.partial.npy")
    np.save(partial, array)
    os.replace(partial, path)


def emit(result: dict) -> None:
    """Prints the command's result as the one JSON line scripts read (the last line of stdout)."""
    print(json.dumps(result), flush=True)


def command(main: Callable[[Sequence[str] | None], int | None]) -> Callable[[Sequence[str] | None], int]:
    """Decorates a command's `main(argv)` so that it returns its exit status under the convention."""

    @functools.wraps(main)
    def wrapped(argv: Sequence[str] | None = None, **hooks) -> int:  # hooks: e.g. a test's after_batch
        return call(functools.partial(main, **hooks) if hooks else main, argv)

    return wrapped


def call(main: Callable[[Sequence[str] | None], int | None], argv: Sequence[str] | None = None) -> int:
    """`main(argv)`'s exit status under the convention: bad input and Ctrl-C as one line on stderr;
    argparse's own exits (bad flags: 2, `--help`: 0) are returned as statuses too."""
    try:
        return int(main(argv) or 0)
    except SystemExit as e:  # argparse, or sys.exit(...) deep in a command
        if e.code is None or isinstance(e.code, int):
            return e.code or 0
        print(f"error: {e.code}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
