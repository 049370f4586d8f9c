"""eval.reference: a policy in the original LIBERO as openpi's LIBERO example drives it. The loop runs
here on a stand-in for `envs_mjx.reference.Drive` (no reference venv): fixture-pose resets made up
to the episode, openpi's 10 wait steps, a request every `replan` steps with what openpi's client
sends, the first `replan` actions of each chunk, cameras only on the steps a request reads, the
step cap and success; then the command: results appended per episode, a rerun that runs nothing,
a crash's cut line dropped, other settings refused. `python -m eval.reference` against the real
original is in docs/BENCHMARKS.md."""

from __future__ import annotations

import json

import numpy as np
import pytest

from envs_mjx import libero_data
from envs_mjx.libero_env import WAIT_ACTION
from eval import reference as ref_eval

PROMPT = "pick up the alphabet soup and place it in the basket"


class FakeDrive:
    """reference.Drive's surface: success once `succeed_at` steps after the wait have run."""

    def __init__(self, succeed_at: int | None = None, success_in_wait: bool = False):
        self.succeed_at, self.success_in_wait = succeed_at, success_in_wait
        self.resets, self.reset_calls, self.actions, self.observed = 0, [], [], []

    def reset(self, episode):
        self.reset_calls.append(episode)
        self.resets += 1
        self.actions, self.observed = [], []
        return False, np.zeros(3)

    def _success(self):
        after_wait = len(self.actions) - ref_eval.WAIT_STEPS
        if after_wait <= 0:
            return self.success_in_wait
        return self.succeed_at is not None and after_wait >= self.succeed_at

    def step(self, action):
        self.actions.append(np.asarray(action, np.float64))
        return self._success(), np.zeros(3)

    def step_observed(self, action):
        ok, state = self.step(action)
        self.observed.append(len(self.actions) - 1)
        frame = np.zeros((256, 256, 3), np.uint8)
        frame[:32, :32] = 255  # raw orientation: the bottom-left corner
        obs = {
            "robot0_eef_pos": np.array([0.1, 0.2, 0.3]),
            "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
            "robot0_gripper_qpos": np.array([0.04, -0.04]),
            "agentview_image": frame,
            "robot0_eye_in_hand_image": frame,
        }
        return ok, state, obs


class FakePolicy:
    """Chunks of 10 whose rows say (call, row); records the requests."""

    def __init__(self):
        self.requests = []

    def infer(self, obs):
        self.requests.append(obs)
        call = len(self.requests) - 1
        chunk = np.zeros((10, 7), np.float32)
        chunk[:, 0], chunk[:, 1] = call / 10, np.arange(10) / 10
        return {"actions": chunk}


def test_an_episode_is_openpis_loop():
    drive, policy = FakeDrive(), FakePolicy()
    executed = []
    r = ref_eval.run_episode(drive, policy, 3, PROMPT, max_steps=12, replan=5, executed=executed)
    np.testing.assert_array_equal(np.array(executed), np.array(drive.actions))  # the wait's included
    assert drive.reset_calls == [0, 1, 2, 3]  # openpi's episodes 0-2's resets first: episode 3's fixture poses
    wait, rest = drive.actions[:10], np.array(drive.actions[10:])
    assert all(np.array_equal(a, WAIT_ACTION) for a in wait) and len(rest) == 12
    assert r == {"success": False, "steps": 12, "first_success_step": None, "policy_calls": 3}
    # Each chunk's first 5 actions, in order; three requests (steps 0, 5, 10).
    np.testing.assert_allclose(rest[:, 0], [0.0] * 5 + [0.1] * 5 + [0.2] * 2, atol=1e-6)
    np.testing.assert_allclose(rest[:, 1], [0, 0.1, 0.2, 0.3, 0.4] * 2 + [0, 0.1], atol=1e-6)
    # The cameras render for the last wait step and the last step of each chunk before a request only.
    assert drive.observed == [9, 14, 19]
    q = policy.requests[0]
    assert q["prompt"] == PROMPT and q["observation/state"].shape == (8,) and q["observation/state"].dtype == np.float32
    np.testing.assert_allclose(q["observation/state"], [0.1, 0.2, 0.3, 0, 0, 0, 0.04, -0.04], atol=1e-6)
    for key in ("observation/image", "observation/wrist_image"):
        img = q[key]
        assert img.shape == (224, 224, 3) and img.dtype == np.uint8
        # Turned 180 degrees as openpi turns robosuite's frames: the raw bottom-left block is bottom-right.
        assert img[-5, -5].min() == 255 and img[5, 5].max() == 0 and img[-5, 5].max() == 0


def test_success_ends_the_episode_and_the_wait_does_not_count():
    drive = FakeDrive(succeed_at=7)
    assert ref_eval.run_episode(drive, FakePolicy(), 0, PROMPT, max_steps=50) == {
        "success": True,
        "steps": 7,
        "first_success_step": 7,
        "policy_calls": 2,
    }
    r = ref_eval.run_episode(FakeDrive(success_in_wait=True), FakePolicy(), 0, PROMPT, max_steps=3)
    assert r["steps"] == 3 and not r["success"]  # judged on the steps after the wait, as openpi does


needs_libero = pytest.mark.skipif(
    not libero_data.available(libero_data.DATA),
    reason="LIBERO's task files are not cached (python -m envs_mjx.libero_data)",
)


@needs_libero
def test_the_command_appends_episodes_resumes_and_refuses_other_settings(tmp_path, monkeypatch, capsys):
    from envs_mjx import reference

    drives = []

    def make_drive(suite, task):
        drives.append(FakeDrive(succeed_at=4 if task == 1 else None))
        return _Context(drives[-1])

    monkeypatch.setattr(reference, "Drive", make_drive)
    monkeypatch.setattr(reference, "ensure_venv", lambda: None)
    out = tmp_path / "ref"
    argv = ["--policy", "noop", "--suite", "libero_object", "--tasks", "0,1", "--init-states", "0:2",
            "--max-steps", "6", "--out", str(out)]  # fmt: skip
    assert ref_eval.main(argv) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["episodes"] == 4 and result["tasks"]["1"]["success"] == 1.0 and result["tasks"]["0"]["success"] == 0.0
    assert result["tasks"]["0"]["failed_inits"] == [0, 1] and result["tasks"]["1"]["mean_steps"] == 4.0
    lines = (out / ref_eval.EPISODES).read_text().splitlines()
    assert [(json.loads(x)["task"], json.loads(x)["init"]) for x in lines] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    saved = sorted(p.name for p in (out / ref_eval.ACTIONS).iterdir())
    assert saved == [f"libero_object_{t}_{i}.npy" for t in (0, 1) for i in (0, 1)]
    a = np.load(out / ref_eval.ACTIONS / "libero_object_1_0.npy")
    assert a.shape == (10 + 4, 7) and a.dtype == np.float32  # the wait, then the steps up to success
    np.testing.assert_array_equal(a, np.array(drives[1].actions[:14], np.float32))  # task 1's env, its first episode
    # A crash mid-write: the cut line goes, that episode runs again, nothing else does.
    (out / ref_eval.EPISODES).write_text("\n".join(lines[:3]) + "\n" + lines[3][:20])
    drives.clear()
    assert ref_eval.main(argv) == 0
    assert len(drives) == 1 and drives[0].reset_calls == [0, 1]  # task 1's env, made up to init 1
    assert len((out / ref_eval.EPISODES).read_text().splitlines()) == 4
    drives.clear()
    assert ref_eval.main(argv) == 0 and drives == []  # all there: nothing runs
    capsys.readouterr()
    assert ref_eval.main([*argv[:-2], "--replan", "4", "--out", str(out)]) == 2
    assert "holds episodes of other settings (replan: 5)" in capsys.readouterr().err


@needs_libero
@pytest.mark.parametrize(
    "extra, message",
    [
        (["--suite", "libero_90"], "libero_90"),
        (["--init-states", "48:52"], "initial states 0..49"),
        (["--replan", "0"], "must be >= 1"),
        (["--policy", "scripted:notice_prob=2"], "notice_prob must be in [0, 1]"),
    ],
)
def test_bad_input_exits_2_with_a_message(tmp_path, monkeypatch, capsys, extra, message):
    from envs_mjx import reference

    monkeypatch.setattr(reference, "ensure_venv", lambda: None)
    base = {"--policy": "noop", "--suite": "libero_object", "--out": str(tmp_path / "x")}
    for flag, value in zip(extra[::2], extra[1::2]):
        base[flag] = value
    argv = [x for kv in base.items() for x in kv]
    assert ref_eval.main(argv) == 2
    assert message in capsys.readouterr().err


class _Context:
    def __init__(self, drive):
        self.drive = drive

    def __enter__(self):
        return self.drive

    def __exit__(self, *exc):
        return False
