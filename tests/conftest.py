"""Shared fixtures, and the fast lane's rule: a test that compiles an MJX scene is marked `slow`.

Compiling an MJX env on CPU takes about a minute, so test modules share one (`object_env`), and
`python -m pytest -m "not slow"` runs everything else in well under two minutes. The rule is
enforced: tests that use a slow fixture are marked `slow` at collection, and any other test that
reaches `mjx.put_model` without the mark fails, saying to add it. (Commands run in a subprocess
escape that check: mark such tests by hand.)
"""

import pytest

# Fixtures that compile an MJX scene or run a command end to end (tens of seconds each): every
# test using one is slow. `full_run` / `uninterrupted`: eval.run's grid (tests/test_eval_run.py);
# `ablation_run`: train.verifier's five ablations (tests/test_train_verifier.py).
SLOW_FIXTURES = frozenset({"object_env", "full_run", "uninterrupted", "ablation_run"})


@pytest.fixture(scope="session")
def object_env():
    """LIBERO-Object task 0 (alphabet soup -> basket), 2 worlds."""
    from envs_mjx import scene, suites  # imported here: test modules without MJX collect fast
    from envs_mjx.env import Env

    return Env(scene.build_scene(suites.load("libero_object", 0)), nworld=2)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


@pytest.fixture(autouse=True)
def _mjx_compiles_only_in_slow_tests(request, monkeypatch):
    if request.node.get_closest_marker("slow") is not None:
        yield
        return
    from mujoco import mjx

    def refuse(*args, **kwargs):
        raise AssertionError(
            f"{request.node.nodeid} compiles an MJX scene: mark it @pytest.mark.slow "
            "(the fast lane, pytest -m 'not slow', must not)"
        )

    monkeypatch.setattr(mjx, "put_model", refuse)
    yield
