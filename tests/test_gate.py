"""The trigger gate: k consecutive samples, cooldown, routing confidence."""

import numpy as np
import pytest

from corrector import gate
from corrector.gate import GateConfig
from corrector.stages import Stage

CERTAIN_GRASP = np.eye(5, dtype=np.float32)[[Stage.GRASP]]


def run(cfg, risks, probs=CERTAIN_GRASP):
    g = gate.init(1)
    fired = []
    for p in risks:
        g, trig, route = gate.update(cfg, g, np.array([p], np.float32), probs)
        fired.append(bool(trig[0]))
    return fired, int(route[0])


def test_needs_k_consecutive_samples_at_or_above_tau():
    cfg = GateConfig()
    fired, route = run(cfg, [0.4, 0.5, 0.9, 0.39, 0.4, 0.4, 0.4, 0.4])
    assert fired == [False] * 7 + [True]  # the 0.39 breaks the first streak; tau itself counts
    assert route == Stage.GRASP


def test_cooldown_suppresses_then_allows_again():
    cfg = GateConfig(k=4, cooldown=10)
    fired, _ = run(cfg, [1.0] * 30)
    idx = [i for i, f in enumerate(fired) if f]
    # First after 4 samples; then 10 ignored samples, during which the streak builds (k=4 reached
    # while cooling), so the next fires on the first sample after the cooldown.
    assert idx[0] == 3 and idx[1] == 3 + 10 + 1
    assert all(b - a == 11 for a, b in zip(idx, idx[1:]))


def test_unconfident_stage_routes_to_unknown_failure():
    probs = np.array([[0.02, 0.02, 0.9, 0.04, 0.02]], np.float32)
    _, route = run(GateConfig(k=1), [1.0], probs)
    assert route == Stage.UNKNOWN_FAILURE
    probs = np.array([[0.01, 0.01, 0.97, 0.005, 0.005]], np.float32)
    _, route = run(GateConfig(k=1), [1.0], probs)
    assert route == Stage.GRASP


def test_batched_environments_are_independent():
    cfg = GateConfig(k=2, cooldown=1)
    g = gate.init(3)
    probs = np.tile(CERTAIN_GRASP, (3, 1))
    seq = [np.array([1.0, 0.0, 1.0]), np.array([1.0, 1.0, 0.0]), np.array([1.0, 1.0, 1.0])]
    out = []
    for r in seq:
        g, trig, _ = gate.update(cfg, g, r.astype(np.float32), probs)
        out.append(np.asarray(trig).tolist())
    assert out == [[False, False, False], [True, False, False], [False, True, False]]


def test_bad_config_is_a_clear_error():
    with pytest.raises(ValueError, match="tau=1.5"):
        GateConfig(tau=1.5)
    with pytest.raises(ValueError, match="k >= 1"):
        GateConfig(k=0)
