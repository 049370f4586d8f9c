"""envs_mjx.crosscheck: bad input exits 2 before the reference is touched; with the reference venv
present (a developer machine that built it), the model cross-check agrees with the original."""

from __future__ import annotations

import json

import pytest

from envs_mjx import crosscheck, reference


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--suite", "libero_object"], "say which check: --scene, --model"),
        (["--model", "--suite", "libero_object", "--tasks", "12"], "tasks 0..9"),
        (["--model", "--suite", "libero_object", "--init", "50"], "init"),
        (["--model", "--suite", "libero_object", "--substeps", "0"], "--substeps"),
        (["--model", "--suite", "libero_nowhere"], "invalid choice"),
    ],
)
def test_bad_input_exits_2_before_the_reference_runs(argv, says, capsys, monkeypatch):
    monkeypatch.setattr(reference, "ensure_venv", lambda: pytest.fail("the reference venv was touched"))
    assert crosscheck.main(argv) == 2
    assert says in capsys.readouterr().err


@pytest.mark.parametrize("given, replayed", [(None, None), ("1:3", (1, 2))])
def test_expert_actions_replay_the_init_states_asked_for(given, replayed, tmp_path, monkeypatch, capsys):
    """--expert-actions replays every saved episode by default, only --init-states where given."""
    import numpy as np

    for i in range(4):
        np.save(tmp_path / f"libero_object_0_{i}.npy", np.zeros((3, 7)))
    seen = []

    def check(suite, task, folder, inits=None):
        seen.append(inits)
        return {"task": task, "episodes": 1, "success_in_original": 1.0, "failed_inits": []}

    monkeypatch.setattr(reference, "ensure_venv", lambda: None)
    monkeypatch.setattr(crosscheck, "expert_actions_check", check)
    argv = ["--suite", "libero_object", "--expert-actions", str(tmp_path)]
    crosscheck.main(argv + (["--init-states", given] if given else []))
    assert seen == [replayed]


@pytest.mark.slow
@pytest.mark.skipif(
    not reference.venv_ready(), reason="the reference venv is not built (python -m envs_mjx.reference --create)"
)
def test_libero_object_task_0_in_mujoco_4_and_mjx_warp_matches_the_original(capsys):
    assert crosscheck.main(["--model", "--suite", "libero_object", "--tasks", "0"]) == 0
    (row,) = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["tasks"]
    assert (row["nq"], row["nv"], row["ngeom"]) == (58, 51, 150)
    assert row["passive_max_dqpos"] > 0.1  # the arm sags: the comparison is not of a body at rest
    assert row["mujoco4_vs_reference_max_dqpos"] < 1e-9
    assert row["warp_vs_mujoco4_max_dqpos"] < 1e-4
