"""The README's promises: every fenced `python` block runs as written, its quick start and CI lines
agree with `.ci/run`, and it stays a short product page."""

from __future__ import annotations

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_LINES = 250  # a product page, not a log


def python_blocks(text: str) -> list[str]:
    """The bodies of the ```python fenced blocks, in order."""
    return re.findall(r"^```python\n(.*?)^```$", text, flags=re.M | re.S)


def test_readme_is_short_and_has_python_examples():
    text = README.read_text()
    assert len(text.splitlines()) <= MAX_LINES
    assert len(python_blocks(text)) >= 2


def test_readme_has_the_lines_ci_runs():
    text = README.read_text()
    assert re.search(r"^pip install .*# install$", text, flags=re.M)
    assert re.search(r"^python -m pytest.*# test$", text, flags=re.M)


@pytest.mark.slow
def test_readme_python_blocks_run_as_written(capsys):
    """Executes the blocks in one namespace, in order, as a reader pasting them would."""
    namespace: dict = {"__name__": "__readme__"}
    for i, block in enumerate(python_blocks(README.read_text())):
        exec(compile(block, f"README.md python block {i}", "exec"), namespace)
    out = capsys.readouterr().out
    assert "expert solved" in out
    assert namespace["records"] and all(r.policy_error is None for r in namespace["records"])
