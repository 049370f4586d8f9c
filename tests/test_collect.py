"""train.collect on CPU: the HDF5 layout, labels, the manifest, and resuming after a lost shard."""

import json
import os

import h5py
import numpy as np
import pytest

from train import collect

ARGS = [
    "--suite",
    "libero_object",
    "--tasks",
    "0",
    "--episodes",
    "4",
    "--shard-size",
    "2",
    "--conditions",
    "clean,combined",
    "--max-steps",
    "12",
]


@pytest.mark.slow
def test_collect_writes_shards_and_resumes(tmp_path, capsys):
    out = str(tmp_path / "ds")
    assert collect.main(ARGS + ["--out", out]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 4
    man = json.load(open(os.path.join(out, "manifest.json")))
    assert sorted(man["shards"]) == ["shard_0_0.hdf5", "shard_0_2.hdf5"]
    with h5py.File(os.path.join(out, "shard_0_2.hdf5")) as f:
        assert f["data"].attrs["task"] == 0 and "alphabet soup" in f["data"].attrs["language"]
        demos = sorted(f["data"])
        assert demos == ["demo_2", "demo_3"]
        g = f["data/demo_3"]
        assert g.attrs["condition"] == "combined" and g.attrs["seed"] == 3 and g.attrs["config"] == "no_assist"
        assert json.loads(g.attrs["perturbation"])["target_shift"]["outcome"] in (
            "applied",
            "skipped_held",
            "skipped_blocked",
            "pending",
        )
        t = g["labels/t"][:]
        np.testing.assert_array_equal(t, np.arange(2, 13, 2))  # every 2 env steps, 12 steps
        assert g["obs/agentview_rgb"].shape == (6, 112, 112, 3) and g["obs/agentview_rgb"].dtype == np.uint8
        assert g["obs/eye_in_hand_rgb"].shape == (6, 112, 112, 3)
        assert g["obs/state"].shape == (6, 8) and g["actions"].shape == (6, 7)
        assert g["obs/agentview_rgb"][:].std() > 5  # a real image, not zeros
        assert set(g["labels/stage"][:]) <= {0, 1, 2, 3, 4, 5}
        # combined: action noise, so the executed actions are not the policy's exact chunk values
        assert np.abs(g["actions"][:]).max() <= 1.0
        first = f["data/demo_2/obs/state"][:]
    # A lost shard (killed before the manifest was updated) is redone on rerun; the other is kept.
    os.remove(os.path.join(out, "shard_0_2.hdf5"))
    man["shards"].pop("shard_0_2.hdf5")
    json.dump(man, open(os.path.join(out, "manifest.json"), "w"))
    kept = os.path.getmtime(os.path.join(out, "shard_0_0.hdf5"))
    assert collect.main(ARGS + ["--out", out]) == 0
    assert os.path.getmtime(os.path.join(out, "shard_0_0.hdf5")) == kept
    with h5py.File(os.path.join(out, "shard_0_2.hdf5")) as f:
        np.testing.assert_array_equal(f["data/demo_2/obs/state"][:], first)  # same seed, same episode
    assert not any(p.endswith(".tmp") for p in os.listdir(out))


def test_other_arguments_in_the_same_folder_are_refused(tmp_path, capsys):
    out = str(tmp_path / "ds")
    os.makedirs(out)
    json.dump({"args": {"suite": "libero_spatial"}, "shards": {}}, open(os.path.join(out, "manifest.json"), "w"))
    assert collect.main(ARGS + ["--out", out]) == 2
    assert "other arguments" in capsys.readouterr().err


class _FailsEpisode1:
    """A policy whose replies for episode 1 fail (as a dead server's would): NaN rows + last_errors."""

    metadata = {"policy": "fails_episode_1", "needs_privileged": True, "needs_images": False}

    def __init__(self):
        from corrector.policy.noop import NoopPolicy

        self.inner, self.last_errors = NoopPolicy(), {}

    def infer_batch(self, obs):
        chunks = self.inner.infer_batch(obs)
        bad = [j for j, o in enumerate(obs) if int(o["privileged/episode"]) == 1]
        chunks[bad] = np.nan
        self.last_errors = {j: "policy server went away" for j in bad}
        return chunks


@pytest.mark.slow
def test_policy_failed_episodes_are_never_written(tmp_path, capsys, monkeypatch):
    from corrector.policy import registry

    monkeypatch.setitem(registry._FACTORIES, "fails_episode_1", _FailsEpisode1)
    out = str(tmp_path / "ds")
    assert collect.main(ARGS + ["--out", out, "--policy", "fails_episode_1"]) == 3
    err = capsys.readouterr().err
    assert "1 of 2 episodes of shard_0_0.hdf5 could not be run" in err and "policy server went away" in err
    assert not os.path.exists(os.path.join(out, "shard_0_0.hdf5"))
    manifest = os.path.join(out, "manifest.json")
    assert not os.path.exists(manifest) or json.load(open(manifest))["shards"] == {}
