"""envs_mjx.suites.step_cap: the one place a command's `--max-steps` default becomes the suite's cap."""

import pytest

from envs_mjx import suites


def test_step_cap_is_the_suites_own_unless_given():
    assert suites.step_cap("libero_object") == 280 and suites.step_cap("libero_spatial") == 220  # openpi's caps
    assert suites.step_cap("libero_spatial", 30) == 30
    with pytest.raises(ValueError, match=r"max_steps must be >= 1 \(None: the suite's cap\), got 0"):
        suites.step_cap("libero_object", 0)
    assert suites.step_cap("libero_goal") == 300  # LIBERO's scenes run LIBERO-Goal
    with pytest.raises(ValueError, match="unknown suite 'libero_100'"):
        suites.step_cap("libero_100")


def test_openpi_caps_cover_liberos_five_suites():
    assert suites.OPENPI_MAX_STEPS == {
        "libero_spatial": 220,
        "libero_object": 280,
        "libero_goal": 300,
        "libero_10": 520,
        "libero_90": 400,
    }  # openpi's examples/libero/main.py
    assert all(suites.openpi_step_cap(s.name) == s.max_steps for s in suites.SUITES.values())
    assert suites.openpi_step_cap("libero_goal") == 300
    with pytest.raises(ValueError, match="unknown suite 'libero_100'"):
        suites.openpi_step_cap("libero_100")
