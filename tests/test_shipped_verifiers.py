"""The verifier checkpoints shipped in docs/results/verifiers load, run one online step, and are the
files the folder's README names (sha256 prefix), so a results store that pins one can be resumed."""

import os
import re

import jax
import numpy as np
import pytest

from corrector import checkpoint, gate
from corrector.learned import online_step, random_inputs
from eval.run import checkpoint_hash

ROOT = os.path.join(os.path.dirname(__file__), "..", "docs", "results", "verifiers")
NAMES = sorted(n for n in os.listdir(ROOT) if os.path.exists(os.path.join(ROOT, n, "checkpoint", checkpoint.META)))


def test_every_shipped_checkpoint_is_listed_with_its_hash():
    with open(os.path.join(ROOT, "README.md")) as f:
        listed = dict(re.findall(r"^\| `(\w+)/` \|.*\| ([0-9a-f]{12}) \|$", f.read(), flags=re.M))
    assert NAMES and sorted(listed) == NAMES
    for name in NAMES:
        assert checkpoint_hash(os.path.join(ROOT, name, "checkpoint")).startswith(listed[name]), name


@pytest.mark.parametrize("name", NAMES)
def test_shipped_checkpoint_runs_an_online_step(name):
    model, meta = checkpoint.load(os.path.join(ROOT, name, "checkpoint"))
    gate.GateConfig(**meta["gate"])  # raises on a gate LearnedMonitor could not run
    init, step = online_step(model)
    x = random_inputs(3)
    carry = init(x)
    for _ in range(2):
        carry, risk, stage = step(carry, x)
    risk, stage = np.asarray(risk), np.asarray(stage)
    assert risk.shape == (3,) and np.all((risk >= 0) & (risk <= 1))
    assert stage.shape == (3, 5) and np.allclose(stage.sum(-1), 1.0, atol=1e-5)
    assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(carry))
