"""Shared fixtures, and the fast lane's rule: a test that compiles an MJX scene is marked `slow`.

Compiling an MJX env on CPU takes about a minute, so test modules share one (`object_env`), and
`python -m pytest -m "not slow"` runs everything else in well under two minutes. The rule is
enforced: tests that use a slow fixture are marked `slow` at collection, and any other test that
reaches `mjx.put_model` without the mark fails, saying to add it. (Commands run in a subprocess
escape that check: mark such tests by hand.)

`@pytest.mark.needs_assets`: the test builds LIBERO's scenes (`envs_mjx.libero_scene.build`) and
is skipped unless LIBERO's assets and robosuite's robot models are cached (`python -m
envs_mjx.libero_data --assets`, `--robot`, ~550 MB) or VLA_CORRECTOR_TEST_ASSETS=1 lets it
download them.
"""

import os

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


NEEDS_ASSETS_REASON = (
    "LIBERO's assets / robosuite's models not cached: python -m envs_mjx.libero_data --assets; --robot "
    "(or set VLA_CORRECTOR_TEST_ASSETS=1 to download them)"
)


def assets_ready() -> bool:
    """Whether tests marked ``needs_assets`` run: the cache holds both, or (VLA_CORRECTOR_TEST_ASSETS
    set) they are fetched now, once."""
    from envs_mjx import libero_data

    if os.environ.get("VLA_CORRECTOR_TEST_ASSETS"):
        libero_data.ensure(libero_data.ASSETS)
        libero_data.ensure(libero_data.ROBOT)
        return True
    return libero_data.available(libero_data.ASSETS) and libero_data.available(libero_data.ROBOT)


def pytest_configure(config):
    config.addinivalue_line("markers", "needs_assets: builds LIBERO's scenes; skipped without LIBERO's assets")


def pytest_collection_modifyitems(config, items):
    ready = None
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
        if item.get_closest_marker("needs_assets") is not None:
            ready = assets_ready() if ready is None else ready
            if not ready:
                item.add_marker(pytest.mark.skip(reason=NEEDS_ASSETS_REASON))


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


@pytest.fixture
def no_envs(monkeypatch):
    """eval.run's env cache refuses to build: a command must validate its input before any env."""
    from eval import run

    def refuse(*a, **k):
        raise AssertionError("an env was built before the input was validated")

    monkeypatch.setattr(run, "_cached", refuse)
