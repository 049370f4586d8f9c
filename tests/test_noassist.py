"""eval.noassist: the arm-stiffness experiment knob and its bad input."""

import numpy as np
import pytest

from envs_mjx import robot
from eval import noassist, run


@pytest.mark.slow
def test_arm_kp_scale_scales_the_arm_servos_only():
    assert noassist.arm_scene_config(1.0) is None  # the default scene, as every stored protocol assumes
    cfg = noassist.arm_scene_config(0.25)
    default = robot.ControllerConfig()
    assert cfg.controller.arm_kp == tuple(0.25 * k for k in default.arm_kp)
    assert cfg.controller.finger_kp == default.finger_kp
    soft, stiff = run.get_env("libero_object", 0, 1, scene_config=cfg), run.get_env("libero_object", 0, 1)
    assert soft is not stiff
    np.testing.assert_allclose(soft.mj_model.actuator_gainprm[:7, 0], 0.25 * stiff.mj_model.actuator_gainprm[:7, 0])
    np.testing.assert_array_equal(soft.mj_model.actuator_gainprm[7:], stiff.mj_model.actuator_gainprm[7:])


@pytest.mark.parametrize("scale", ["0", "-1", "nan", "inf"])
def test_a_bad_arm_kp_scale_is_a_clear_error(scale, capsys):
    assert noassist.main(["--tasks", "0", "--seeds", "1", "--arm-kp-scale", scale]) == 2
    assert "--arm-kp-scale must be a positive number" in capsys.readouterr().err
