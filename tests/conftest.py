"""Shared fixtures. Compiling an MJX env on CPU takes ~1 min, so test modules share one."""

import pytest


@pytest.fixture(scope="session")
def object_env():
    """LIBERO-Object task 0 (alphabet soup -> basket), 2 worlds."""
    from envs_mjx import scene, suites  # imported here: test modules without MJX collect fast
    from envs_mjx.env import Env

    return Env(scene.build_scene(suites.load("libero_object", 0)), nworld=2)
