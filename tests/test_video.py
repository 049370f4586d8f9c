"""eval.video without a simulation: the strip's threshold is the gate of the monitor that ran (a
shipped checkpoint's own tau, not the rule gate's 0.40), drawn on that row of the GIF; the frame
stride is the monitor's sampling stride. (A replay of a stored episode: tests/test_eval_run.py.)"""

import os
import types

import numpy as np
import pytest
from PIL import Image

from corrector import gate, learned
from eval import video

# Shipped with a gate chosen on validation whose tau (0.2) is not the rule gate's default (0.40).
CHECKPOINT = os.path.join(os.path.dirname(__file__), "..", "docs", "results", "verifiers", "spatial360", "checkpoint")
STEPS = 12  # env steps of the synthetic episode: STEPS / FRAME_EVERY frames
PROBE_X = 10  # px: a column of the strip clear of the readout text (right) and of trigger ticks


class FakeEnv:
    """What LearnedMonitor reads from an Env when it is built: the scene's object and goal names."""

    nworld = 1
    scene = types.SimpleNamespace(target="alphabet_soup_1", goal_owner="basket_1", goal="basket_1")


def synthetic_strip(monitor) -> video.Filmstrip:
    """A Filmstrip as after a STEPS-step episode: black views, no risk reading (no curve), no stage."""
    strip = video.Filmstrip(monitor)
    black = np.zeros((112, 112, 3), np.uint8)
    strip.frames = [(t, black, black) for t in range(video.FRAME_EVERY, STEPS + 1, video.FRAME_EVERY)]
    strip.risk, strip.stage = [float("nan")] * STEPS, [-1] * STEPS
    return strip


def threshold_rows(path: str) -> list[int]:
    """Rows of the GIF's first frame whose PROBE_X pixel has the threshold colour."""
    frame = np.asarray(Image.open(path).convert("RGB"))
    return [int(y) for y in np.flatnonzero((frame[:, PROBE_X] == video.THRESHOLD_COLOUR).all(-1))]


@pytest.fixture(scope="module")
def shipped_monitor():
    return learned.LearnedMonitor.load(CHECKPOINT, FakeEnv())


def test_the_strip_draws_the_learned_monitors_own_gate(shipped_monitor, tmp_path):
    tau = shipped_monitor.gate_cfg.tau
    assert tau != gate.GateConfig().tau, "the test needs a checkpoint whose gate is not the rule gate's"
    strip = synthetic_strip(shipped_monitor)
    assert strip.tau == tau
    path = video.render_gif(strip, {"triggers": []}, "Learned Binary + Prompt", 10, str(tmp_path / "v.gif"))
    side = 112 * video.VIDEO_SCALE
    box = video.StripBox(top=side + video.CAPTION_HEIGHT, width=2 * side, steps=STEPS)
    assert threshold_rows(path) == [box.y(tau)]
    assert box.y(tau) != box.y(gate.GateConfig().tau)


def test_gate_tau_is_the_monitors_gate_tau():
    rule = types.SimpleNamespace(gate_cfg=gate.GateConfig())  # RuleMonitor's gate: the default
    assert video.gate_tau(rule) == gate.GateConfig().tau
    assert video.gate_tau(types.SimpleNamespace(gate_cfg=gate.GateConfig(tau=0.7))) == 0.7
    assert video.gate_tau(None) is None and video.Filmstrip().tau is None
    with pytest.raises(TypeError, match="has no gate_cfg"):
        video.gate_tau(object())


def test_no_monitor_draws_no_strip(tmp_path):
    path = video.render_gif(synthetic_strip(None), {"triggers": []}, "No Assistance", 10, str(tmp_path / "v.gif"))
    gif = Image.open(path)
    assert gif.n_frames == STEPS // video.FRAME_EVERY
    assert gif.size == (2 * 112 * video.VIDEO_SCALE, 112 * video.VIDEO_SCALE + video.CAPTION_HEIGHT)
    assert threshold_rows(path) == []


def test_frames_follow_the_monitors_sampling_stride():
    assert video.FRAME_EVERY == gate.SAMPLE_EVERY == gate.GateConfig().interval
