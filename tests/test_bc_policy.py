"""corrector.policy.tokenizer / bc and train.policy: tokenizer, model wiring, overfit, resume, the
registry entry, and the refusals (checkpoints, data). Tiny model and synthetic demos on the CPU."""

import dataclasses
import json
import os
import shutil
import threading
import time
import types

import jax
import numpy as np
import pytest
from flax import nnx

from corrector import prompts
from corrector.policy import Policy, PolicyError, bc, registry
from corrector.policy.tokenizer import PAD, UNK, Tokenizer
from envs_mjx import libero_data
from train import policy as train_policy
from train.policy import Demo, DemoError, read_demos, write_demos

SUITE = "libero_object"
needs_libero = pytest.mark.skipif(
    not libero_data.available(libero_data.DATA),
    reason="LIBERO's task files are not cached (python -m envs_mjx.libero_data fetches them, 5.5 MB)",
)
# 224 px in, 16 px working resolution, 8 channels: compiles and trains in seconds on a CPU.
TINY = {
    "pool": 14,
    "channels": [8, 8],
    "strides": [2, 2],
    "groups": 4,
    "keypoints": 4,
    "embed": 16,
    "text_layers": 1,
    "text_heads": 2,
    "state_hidden": 8,
    "hidden": 32,
}
# Every run of this file trains with one setting, so the train step compiles once.
RUN = ["--steps", "100", "--batch", "8", "--lr", "1e-2", "--warmup", "10", "--shift", "0", "--val-fraction", "0.25",
       "--eval-every", "50", "--save-every", "50"]  # fmt: skip
KETCHUP = "pick up the ketchup and place it in the basket"
MILK = "pick up the milk and place it in the basket"
ACTION = {  # a constant action per prompt
    KETCHUP: np.array([0.5, -0.3, 0.2, 0.0, 0.1, -0.2, 1.0], np.float32),
    MILK: np.array([-0.4, 0.3, -0.1, 0.2, -0.1, 0.1, -1.0], np.float32),
}


def demo(prompt: str, t: int = 12, seed: int = 0, action=None) -> Demo:
    rng = np.random.default_rng(seed)  # the same seed gives the same views: only the prompt tells them apart
    return Demo(
        agentview=rng.integers(0, 256, (t, 224, 224, 3), dtype=np.uint8),
        wrist=rng.integers(0, 256, (t, 224, 224, 3), dtype=np.uint8),
        state=rng.normal(size=(t, 8)).astype(np.float32),
        actions=np.tile(ACTION[prompt] if action is None else action, (t, 1)),
        prompt=prompt,
    )


def obs(prompt: str, d: Demo | None = None, i: int = 0) -> dict:
    d = d or demo(prompt)
    return {
        "observation/image": d.agentview[i],
        "observation/wrist_image": d.wrist[i],
        "observation/state": d.state[i],
        "prompt": prompt,
    }


def args(data, out, *extra) -> list[str]:
    return ["--suite", SUITE, "--data", str(data), "--out", str(out), "--model-config", json.dumps(TINY), *extra]


# ---- tokenizer -----------------------------------------------------------------------------------


def test_tokenizer_round_trip_unknown_words_and_storage():
    tok = Tokenizer.from_texts(["Put the bowl on the plate.", "open the drawer"])
    assert tok.vocab == sorted(tok.vocab) == [".", "bowl", "drawer", "on", "open", "plate", "put", "the"]
    ids = tok.encode("put the Bowl on the plate.", max_len=10)
    assert ids.dtype == np.int32 and ids.shape == (10,)
    assert ids[:7].tolist() == [8, 9, 3, 5, 9, 7, 2] and (ids[7:] == PAD).all()
    assert tok.decode(ids) == "put the bowl on the plate ."
    assert tok.ids("close the microwave") == [UNK, 9, UNK] and tok.unknown("close the microwave") == [
        "close",
        "microwave",
    ]
    assert tok.encode_batch(["open", "the drawer"], 3).tolist() == [[6, 0, 0], [9, 4, 0]]
    back = Tokenizer.from_dict(json.loads(json.dumps(tok.as_dict())))
    assert back.vocab == tok.vocab and len(back) == len(tok) == 10
    with pytest.raises(ValueError, match="prompt has 7 tokens; this tokenizer encodes at most 4"):
        tok.encode("put the bowl on the plate.", 4)
    with pytest.raises(ValueError, match="not a word-level tokenizer record"):
        Tokenizer.from_dict({"vocab": ["a"]})


@needs_libero
def test_suite_vocabulary_covers_every_recovery_prompt():
    from envs_mjx import bddl

    tok = Tokenizer.for_suite(SUITE)
    assert Tokenizer.for_suite(SUITE).vocab == tok.vocab  # deterministic
    longest = 0
    for task in libero_data.task_order(SUITE):
        q = libero_data.task_language(task)
        names = [prompts.object_name(n) for n in bddl.load_task(SUITE, task).obj_of_interest]
        for stage in prompts.DIRECTIVES:
            for obj in names:
                p = prompts.recovery_prompt(q, prompts.RecoveryRecord(stage, obj, names[-1]))
                assert tok.unknown(p) == [], p
                longest = max(longest, len(tok.ids(p)))
    assert 20 < longest <= bc.BCConfig().max_tokens


# ---- model ---------------------------------------------------------------------------------------


def test_model_shapes_bounds_and_language_conditioning():
    tok = Tokenizer.from_texts([KETCHUP, MILK])
    cfg = bc.BCConfig.from_dict({**bc.BCConfig().as_dict(), **TINY})
    model = bc.BCModel(cfg, len(tok), rngs=nnx.Rngs(0))
    forward = nnx.jit(lambda m, *x: (*m(*x), m.act(*x)))  # jitted: op-by-op on a CPU is slower than compiling
    d = demo(KETCHUP, t=4)
    tokens = tok.encode_batch([KETCHUP, MILK, KETCHUP, MILK], cfg.max_tokens)
    # Rows 0 and 1: the same views and state, another prompt.
    views = [d.agentview[[0, 0, 1, 2]], d.wrist[[0, 0, 1, 2]], d.state[[0, 0, 1, 2]]]
    arm, logit, acts = (np.asarray(a) for a in forward(model, *views, tokens))
    assert arm.shape == (4, 10, 6) and logit.shape == (4, 10) and acts.shape == (4, 10, 7)
    assert (abs(acts[..., :6]) <= 1).all() and set(np.unique(acts[..., 6])) <= {-1.0, 1.0}
    assert abs(arm[0] - arm[1]).max() > 1e-4  # language is wired in
    # Padding does not leak into the language embedding: fewer pad tokens give the same output.
    short, _, _ = forward(model, *views, tokens[:, :32])
    np.testing.assert_allclose(np.asarray(short), arm, atol=1e-5)
    batch = {
        "images_agent": views[0],
        "images_wrist": views[1],
        "state": views[2],
        "tokens": tokens,
        "actions": np.tile(ACTION[KETCHUP], (4, 10, 1)),
        "mask": np.array([[1.0] * 10, [1.0] * 4 + [0.0] * 6, [0.0] * 10, [0.0] * 10]),
    }
    loss, m = nnx.jit(bc.bc_loss)(model, batch)
    assert np.isfinite(float(loss)) and float(m["weight"]) == 14.0
    assert float(loss) == pytest.approx(float(m["arm_l1"] + m["gripper_bce"]), rel=1e-5)
    # The arm targets are normalised by the data's range: its ends map to -1 and +1.
    model.set_statistics(np.zeros(8), np.ones(8), [-0.5] * 7, [0.5, 0.5, 0.5, 0.5, 0.5, 0.25, 1.0])
    z = np.asarray(model.normalize_arm(np.array([[-0.5, 0.0, 0.5, 0.25, 1.0, 0.25]])))
    np.testing.assert_allclose(z, [[-1.0, 0.0, 1.0, 0.5, 1.0, 1.0]], atol=1e-6)


def test_photometric_jitter_is_per_image_bounded_and_off_at_zero():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (64, 8, 8, 3), dtype=np.uint8)
    key = jax.random.PRNGKey(3)
    assert train_policy.random_photometric(key, images, 0.0) is images
    out = np.asarray(train_policy.random_photometric(key, images, 0.1))
    assert out.dtype == np.uint8 and out.shape == images.shape
    # Each image is an affine map of itself, its own: fit gain and offset per image and channel.
    x, y = images.reshape(64, -1, 3).astype(float), out.reshape(64, -1, 3).astype(float)
    inside = (y > 0) & (y < 255)  # the clipped pixels say nothing of the map
    gains = np.array(
        [[np.polyfit(x[i, inside[i, :, c], c], y[i, inside[i, :, c], c], 1)[0] for c in range(3)] for i in range(64)]
    )
    assert np.all(np.abs(gains - 1) < 0.1 + 0.02) and gains.std(axis=0).min() > 0.02  # within 1 +- 0.1, varied
    assert not np.array_equal(gains[:, 0], gains[:, 1])  # a gain per channel
    np.testing.assert_array_equal(out, np.asarray(train_policy.random_photometric(key, images, 0.1)))  # keyed
    with pytest.raises(ValueError, match=r"--photometric must be in \[0, 1\)"):
        train_policy.check(dataclasses.replace(train_policy.TrainConfig(suite="libero_object"), photometric=1.5))
    with pytest.raises(ValueError, match=r"--time-limit, --until >= 0; got"):
        train_policy.check(dataclasses.replace(train_policy.TrainConfig(suite="libero_object"), until=-1))


def test_default_config_fits_the_size_limit():
    model = nnx.eval_shape(lambda: bc.BCModel(bc.BCConfig(), 130, rngs=nnx.Rngs(0)))
    n = sum(x.size for x in jax.tree.leaves(nnx.state(model)))
    assert 1_500_000 < n and 4 * n < 12 * 2**20  # float32 weights well under the 20 MB a shipped checkpoint may take


# ---- training, the policy, resume ------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Two prompts over identical views, each with its own constant action, overfit in one straight run."""
    if not libero_data.available(libero_data.DATA):
        pytest.skip("LIBERO's task files are not cached (python -m envs_mjx.libero_data)")
    root = tmp_path_factory.mktemp("bc")
    write_demos(root / "demos", [demo(KETCHUP, seed=0), demo(MILK, seed=0)], SUITE)
    write_demos(root / "demos", [demo(KETCHUP, seed=1, t=5), demo(MILK, seed=1, t=5)], SUITE)  # a second shard
    assert train_policy.main(args(root / "demos", root / "run", *RUN), progress=False) == 0
    return root


def test_overfit_policy_follows_each_prompt(trained):
    policy = registry.from_spec(f"bc:{trained / 'run'}")
    assert isinstance(policy, bc.BCPolicy) and isinstance(policy, Policy)
    d = demo(KETCHUP, seed=0)
    out = policy.infer_batch([obs(KETCHUP, d, 3), obs(MILK, d, 3)])  # the same views, the prompt differs
    assert out.shape == (2, 10, 7) and out.dtype == np.float32 and policy.last_errors == {}
    for row, prompt in zip(out, (KETCHUP, MILK)):
        np.testing.assert_allclose(row[:, :6], np.tile(ACTION[prompt][:6], (10, 1)), atol=0.05)
        assert (row[:, 6] == ACTION[prompt][6]).all()
    m = policy.metadata
    assert (m["policy"], m["suite"], m["chunk"], m["replan"], m["needs_images"]) == ("bc", SUITE, [10, 7], 5, True)
    assert (
        len(m["checkpoint_hash"]) == 16
        and m["checkpoint_hash"] == registry.make("bc", path=str(trained / "run")).metadata["checkpoint_hash"]
    )
    metrics = json.loads((trained / "run" / "metrics.json").read_text())
    assert metrics["complete"] and metrics["steps"] == 100 and metrics["demos"]["val"] == 1
    assert metrics["history"][-1]["train_loss"] < metrics["history"][0]["train_loss"]
    assert "val_loss" in metrics["history"][-1] and metrics["checkpoint_mb"] < 1 and metrics["params"] == m["params"]


def test_policy_batch_errors_and_recovery_prompts(trained):
    policy = registry.from_spec(f"bc:{trained / 'run'},replan=3")
    good = obs(KETCHUP)
    recovery = prompts.recovery_prompt(KETCHUP, prompts.RecoveryRecord(prompts.Stage.GRASP, "ketchup", "basket"))
    bad_image = {**good, "observation/image": good["observation/image"].astype(np.float32)}
    bad_state = {**good, "observation/state": np.full(8, np.nan)}
    no_prompt = {k: v for k, v in good.items() if k != "prompt"}
    too_long = {**good, "prompt": "basket " * 100}
    out = policy.infer_batch([good, bad_image, {**good, "prompt": recovery}, bad_state, no_prompt, too_long, "x"])
    assert out.shape == (7, 10, 7) and policy.metadata["replan"] == 3
    assert np.isfinite(out[[0, 2]]).all() and np.isnan(out[[1, 3, 4, 5, 6]]).all()
    assert sorted(policy.last_errors) == [1, 3, 4, 5, 6]
    assert "observation/image is float32 (224, 224, 3); expected uint8" in policy.last_errors[1]
    assert "observation/state" in policy.last_errors[3] and "lacks ['prompt']" in policy.last_errors[4]
    assert "prompt has 100 tokens" in policy.last_errors[5] and "expected openpi's dict" in policy.last_errors[6]
    assert policy.infer(good)["actions"].shape == (10, 7)
    np.testing.assert_allclose(policy.infer(good)["actions"], out[0], atol=1e-5)  # padding leaves a row as it was
    with pytest.raises(PolicyError, match="lacks"):
        policy.infer(no_prompt)


def test_missing_and_incompatible_checkpoints_are_named(trained, tmp_path):
    with pytest.raises(ValueError, match=r"no bc policy checkpoint at .*python -m train.policy --suite S"):
        registry.from_spec(f"bc:{tmp_path / 'nothing'}")
    with pytest.raises(ValueError, match=r"a path .* or a suite"):
        bc.BCPolicy()
    if not (bc.shipped("libero_90") / bc.META).exists():
        with pytest.raises(
            ValueError, match=r"no shipped bc policy for suite 'libero_90'.*--policy bc:runs/policy_libero_90"
        ):
            registry.from_spec("bc:suite=libero_90")
    with pytest.raises(ValueError, match=r"trained on suite 'libero_object'; expected 'libero_spatial'"):
        bc.BCPolicy(str(trained / "run"), suite="libero_spatial")
    other = tmp_path / "other"
    shutil.copytree(trained / "run" / "checkpoint", other)
    meta = json.loads((other / bc.META).read_text())
    meta["observation"] = {**meta["observation"], "image": [112, 112, 3]}
    (other / bc.META).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"trained on observations .*112.*takes openpi's LIBERO observations .*224"):
        bc.BCPolicy(str(other))
    with pytest.raises(ValueError, match=r"replan must be an integer in \[1, 10\]"):
        registry.from_spec(f"bc:{trained / 'run'},replan=11")


def test_checkpoint_loads_whatever_layout_its_flax_version_saved(trained, tmp_path):
    """A checkpoint is read as its arrays by path: one saved as another Flax version lays out
    nnx.State (nested dicts, list indices as strings, each Variable's array under 'value') loads to
    the same weights; a missing or misshapen array is named."""
    import orbax.checkpoint as ocp

    model, _, _ = bc.load(str(trained / "run"))
    nested: dict = {}
    for key, leaf in bc.flat_state(model).items():
        node = nested
        for part in key.split("/"):
            node = node.setdefault(part, {})
        node["value"] = np.asarray(leaf)

    def rewrite(name, tree):
        folder = tmp_path / name
        shutil.copytree(trained / "run" / "checkpoint", folder, ignore=shutil.ignore_patterns(bc.STATE))
        ckptr = ocp.StandardCheckpointer()
        ckptr.save(str(folder / bc.STATE), tree)
        ckptr.wait_until_finished()
        return folder

    other, _, _ = bc.load(str(rewrite("nested", nested)))
    assert bc.state_hash(other) == bc.state_hash(model)
    del nested["fuse1"]
    nested["action_low"]["value"] = np.zeros(3, np.float32)
    with pytest.raises(
        ValueError, match=r"weights do not fit its config \(missing \['fuse1/.*other shapes \['action_low'\]"
    ):
        bc.load(str(rewrite("broken", nested)))


def test_bare_bc_serves_each_prompt_by_its_suites_shipped_checkpoint(trained, tmp_path, monkeypatch):
    """`--policy bc`: the shipped checkpoints, a request routed by its instruction's suite (recovery
    directive stripped); an instruction of no shipped suite is a NaN row with the reason."""
    monkeypatch.setattr(bc, "SHIPPED", tmp_path / "none")
    with pytest.raises(ValueError, match=r"no shipped bc policy in .*--policy bc:runs/policy_S"):
        registry.from_spec("bc")
    shutil.copytree(trained / "run" / "checkpoint", tmp_path / "shipped" / SUITE / "checkpoint")
    monkeypatch.setattr(bc, "SHIPPED", tmp_path / "shipped")
    router, alone = registry.from_spec("bc:replan=3"), registry.from_spec(f"bc:{trained / 'run'}")
    assert isinstance(router, bc.ShippedPolicies) and isinstance(router, Policy)
    m = router.metadata
    assert (m["suites"], m["chunk"], m["replan"]) == ([SUITE], [10, 7], 3)
    assert m["checkpoint_hash"] == {SUITE: alone.metadata["checkpoint_hash"]}
    recovery = prompts.recovery_prompt(KETCHUP, prompts.RecoveryRecord(prompts.Stage.GRASP, "ketchup", "basket"))
    drawer = "Open the middle drawer of the cabinet."  # LIBERO-Goal's: no shipped checkpoint of that suite
    batch = [obs(KETCHUP), obs(MILK), {**obs(KETCHUP), "prompt": recovery}, {**obs(KETCHUP), "prompt": drawer}, "x"]
    out = router.infer_batch(batch)
    np.testing.assert_allclose(out[:3], alone.infer_batch(batch[:3]), atol=1e-5)
    assert np.isnan(out[3:]).all() and sorted(router.last_errors) == [3, 4]
    assert "none of LIBERO's instructions of the shipped policies' suites (libero_object)" in router.last_errors[3]
    assert "expected openpi's dict" in router.last_errors[4]
    with pytest.raises(PolicyError, match="none of LIBERO's instructions"):
        router.infer({**obs(KETCHUP), "prompt": drawer})
    assert router.infer(obs(MILK))["actions"].shape == (10, 7)


def test_the_time_limit_counts_the_reading_of_the_data(trained, tmp_path, monkeypatch):
    """A job boxed by --time-limit must end within its box: a read of the demonstrations that takes
    longer than the limit leaves one step, saved, not a run killed from outside with nothing."""
    clock = {"offset": 0.0}
    monkeypatch.setattr(train_policy, "time", types.SimpleNamespace(time=lambda: time.time() + clock["offset"]))
    read = train_policy.read_demos

    def slow_read(*a, **k):
        clock["offset"] += 1000.0  # the read took 1000 s
        return read(*a, **k)

    monkeypatch.setattr(train_policy, "read_demos", slow_read)
    out = tmp_path / "boxed"
    assert train_policy.main(args(trained / "demos", out, *RUN, "--time-limit", "500"), progress=False) == 3
    assert json.loads((out / "checkpoint" / bc.META).read_text())["train"]["steps"] == 1


def test_stopped_and_killed_run_resumes_to_the_uninterrupted_one(trained):
    resumed = trained / "resumed"

    def kill_at_4(step):
        if step == 4:
            raise KeyboardInterrupt  # killed mid-run: step 4's update is lost, step 3's save is not

    # --time-limit: saves and stops after the first step (exit 3, incomplete), a usable checkpoint written.
    assert train_policy.main(args(trained / "demos", resumed, *RUN, "--time-limit", "1e-9"), progress=False) == 3
    meta = json.loads((resumed / "checkpoint" / bc.META).read_text())
    assert meta["train"]["steps"] == 1 and not meta["train"]["complete"]
    # --until: stops after that step of the same schedule, its policy written.
    assert train_policy.main(args(trained / "demos", resumed, *RUN, "--until", "2"), progress=False) == 3
    assert json.loads((resumed / "checkpoint" / bc.META).read_text())["train"]["steps"] == 2
    assert (
        train_policy.main(
            args(trained / "demos", resumed, *RUN, "--save-every", "3"), progress=False, after_step=kill_at_4
        )
        == 130
    )
    assert train_policy.main(args(trained / "demos", resumed, *RUN), progress=False) == 0
    (ma, _, _), (mb, _, _) = bc.load(str(resumed)), bc.load(str(trained / "run"))
    la, lb = jax.tree.leaves(nnx.state(ma)), jax.tree.leaves(nnx.state(mb))
    assert len(la) == len(lb) and all(np.allclose(x, y, atol=1e-6) for x, y in zip(la, lb))
    ha = json.loads((resumed / "metrics.json").read_text())["history"]
    hb = json.loads((trained / "run" / "metrics.json").read_text())["history"]
    assert [r["step"] for r in ha] == [r["step"] for r in hb] == [50, 100]
    assert ha[-1]["train_loss"] == pytest.approx(hb[-1]["train_loss"], abs=1e-5)
    assert ha[-1]["val_loss"] == pytest.approx(hb[-1]["val_loss"], abs=1e-5)
    # A rerun of a finished run trains nothing; other arguments are refused before any work.
    assert train_policy.main(args(trained / "demos", resumed, *RUN), progress=False) == 0
    assert json.loads((resumed / "metrics.json").read_text())["steps"] == 100
    assert train_policy.main(args(trained / "demos", resumed, *RUN, "--lr", "1e-3"), progress=False) == 2


# ---- data ----------------------------------------------------------------------------------------


def test_demos_with_nan_or_empty_episodes_are_refused_with_counts(tmp_path, capsys):
    nan = demo(KETCHUP, t=4)
    nan.actions[1, 2] = np.nan
    nan2 = demo(MILK, t=4)
    nan2.state[0, :2] = np.inf
    empty = Demo(np.zeros((0, 224, 224, 3), np.uint8), np.zeros((0, 224, 224, 3), np.uint8), np.zeros((0, 8)),
                 np.zeros((0, 7)), MILK)  # fmt: skip
    write_demos(tmp_path / "d", [demo(KETCHUP, t=3), nan, empty, nan2], SUITE)
    with pytest.raises(DemoError) as e:
        read_demos(str(tmp_path / "d"), SUITE)
    msg = str(e.value)
    assert "of 4 demos, 2 contain NaN/inf in state or actions: shard_00000.hdf5/demo_1 (1 values)" in msg
    assert "demo_3 (2 values)" in msg and "1 are empty (T = 0): shard_00000.hdf5/demo_2" in msg
    assert train_policy.main(args(tmp_path / "d", tmp_path / "out"), progress=False) == 2
    assert "2 contain NaN/inf" in capsys.readouterr().err and not (tmp_path / "out").exists()
    with pytest.raises(DemoError, match="holds demos of suite 'libero_object'; expected 'libero_goal'"):
        read_demos(str(tmp_path / "d"), "libero_goal")
    small = demo(KETCHUP, t=2)
    small.agentview = small.agentview[:, :112, :112]
    write_demos(tmp_path / "s", [small], SUITE)
    with pytest.raises(
        DemoError, match=r"demo_0: obs/eye_in_hand_rgb is uint8 \(2, 224, 224, 3\); expected \(T, 112, 112, 3\)"
    ):
        read_demos(str(tmp_path / "s"), SUITE)
    mixed = demo(MILK, t=2)
    mixed.agentview, mixed.wrist = mixed.agentview[:, :112, :112], mixed.wrist[:, :112, :112]
    write_demos(tmp_path / "m", [demo(KETCHUP, t=2), mixed], SUITE)
    with pytest.raises(DemoError, match="views of 112 and 224 px; every demo of one training run needs the same size"):
        read_demos(str(tmp_path / "m"), SUITE)
    odd = demo(MILK, t=2)
    odd.agentview, odd.wrist = odd.agentview[:, :100, :100], odd.wrist[:, :100, :100]
    write_demos(tmp_path / "o", [odd], SUITE)
    capsys.readouterr()
    assert train_policy.main(args(tmp_path / "o", tmp_path / "out_o"), progress=False) == 2
    err = capsys.readouterr().err
    assert "views of 100 px; the policy takes 224 px (openpi's) or views average-pooled toward its working" in err
    assert "resolution 16 px (224, 112, 32, 16 px" in err and not (tmp_path / "out_o").exists()
    with pytest.raises(FileNotFoundError, match="no demonstration folder"):
        read_demos(str(tmp_path / "none"), SUITE)


def test_pooled_views_give_the_full_views_outputs_and_several_folders_read_as_one(tmp_path):
    cfg = bc.BCConfig(**{**TINY, "channels": (8, 8), "strides": (2, 2)})
    model = bc.BCModel(cfg, vocab_size=40, rngs=nnx.Rngs(0))
    d = demo(KETCHUP, t=3)
    tokens = np.tile(np.arange(1, 9, dtype=np.int32), (3, 1))
    full = model(d.agentview, d.wrist, d.state, tokens)
    for factor in (2, 7, 14):  # 112, 32 and 16 px: the working resolution
        agent, wrist = bc.pooled_views(d.agentview, factor), bc.pooled_views(d.wrist, factor)
        assert agent.shape == (3, 224 // factor, 224 // factor, 3) and agent.dtype == np.uint8
        part = model(agent, wrist, d.state, tokens)
        for a, b in zip(full, part):  # the pooled views are rounded to uint8: 0.5 of 255 at most
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=0.05)
    with pytest.raises(ValueError, match="views of 56 px; the policy takes 224 px"):
        model(d.agentview[:, :56, :56], d.wrist[:, :56, :56], d.state, tokens)
    a, b = demo(KETCHUP, t=3), demo(MILK, t=4, seed=1)
    a.attrs, b.attrs = {"task": 0, "episode": 5}, {"task": 0, "episode": 5}  # one name, two processes
    write_demos(tmp_path / "a", [a], SUITE)
    write_demos(tmp_path / "b", [b], SUITE)
    both = read_demos(f"{tmp_path / 'a'},{tmp_path / 'b'}", SUITE)
    assert both.offsets.tolist() == [0, 3, 7] and both.prompts == [KETCHUP, MILK]
    assert both.names == [f"{tmp_path / 'a'}/shard_00000.hdf5/demo_0", f"{tmp_path / 'b'}/shard_00000.hdf5/demo_0"]
    assert len(set(both.groups)) == 2  # episodes of different folders stay apart in the split
    assert both.fingerprint != read_demos(str(tmp_path / "a"), SUITE).fingerprint
    with pytest.raises(DemoError, match="names a folder twice"):
        read_demos(f"{tmp_path / 'a'},{tmp_path / 'a'}", SUITE)


def test_every_compression_reads_back_the_same_demos(tmp_path):
    import h5py

    a, b = demo(KETCHUP, t=3), demo(MILK, t=5, seed=1)
    for c in train_policy.COMPRESSIONS:
        write_demos(tmp_path / c, [a], SUITE, compression=c)
        write_demos(tmp_path / "mixed", [b if c == "lzf" else a], SUITE, compression=c)  # one folder, three kinds
        with h5py.File(tmp_path / c / "shard_00000.hdf5") as f:
            assert f[f"data/demo_0/obs/{train_policy.VIEWS[0]}"].compression == (None if c == "none" else c)
        d = read_demos(str(tmp_path / c), SUITE)
        np.testing.assert_array_equal(d.agent, a.agentview)
        np.testing.assert_array_equal(d.wrist, a.wrist)
    mixed = read_demos(str(tmp_path / "mixed"), SUITE)
    assert mixed.offsets.tolist() == [0, 3, 8, 11] and mixed.prompts == [KETCHUP, MILK, KETCHUP]
    np.testing.assert_array_equal(mixed.agent[3:8], b.agentview)
    with pytest.raises(ValueError, match="compression 'zstd': pass one of gzip, lzf, none"):
        write_demos(tmp_path / "x", [a], SUITE, compression="zstd")


def test_demo_round_trip_and_chunk_targets(tmp_path):
    a, b = demo(KETCHUP, t=3), demo(MILK, t=12, seed=1)
    b.attrs = {"task": 4, "success": True}
    write_demos(tmp_path / "d", [a], SUITE)
    write_demos(tmp_path / "d", [b], SUITE)
    d = read_demos(str(tmp_path / "d"), SUITE)
    assert d.names == ["shard_00000.hdf5/demo_0", "shard_00001.hdf5/demo_1"] and d.prompts == [KETCHUP, MILK]
    assert d.offsets.tolist() == [0, 3, 15] and (d.agent[3:] == b.agentview).all() and (d.wrist[:3] == a.wrist).all()
    tr, val, held = train_policy.split_demos(d, 0.0, 0)
    assert held == [] and len(tr.frames) == 15 and len(val.frames) == 0
    tokens = np.arange(2)[:, None] + np.zeros((2, 4), np.int32)  # demo e's prompt -> row e
    batch = train_policy.make_batch(d, tr, np.array([1, 3, 14]), tokens, 10)
    assert batch["mask"].sum(axis=1).tolist() == [2, 10, 1] and batch["tokens"][:, 0].tolist() == [0, 1, 1]
    np.testing.assert_array_equal(batch["actions"][0, :2], np.tile(ACTION[KETCHUP], (2, 1)))
    np.testing.assert_array_equal(batch["actions"][1], np.tile(ACTION[MILK], (10, 1)))
    # Each epoch visits every step once; batches are a function of (seed, step) only.
    pos = np.concatenate([train_policy.batch_positions(0, s, 4, 15) for s in range(15)])
    assert all(sorted(pos[e * 15 : (e + 1) * 15]) == list(range(15)) for e in range(4))
    assert (train_policy.batch_positions(0, 7, 4, 15) == pos[28:32]).all()


def test_batches_are_built_ahead_in_order_and_errors_reach_the_loop():
    made = []

    def make(step):
        made.append(step)
        if step == 7:
            raise ValueError("bad step 7")
        return step * 10

    got = [(s, b) for s, b in train_policy.prefetched(make, range(3, 6))]
    assert got == [(3, 30), (4, 40), (5, 50)]
    with pytest.raises(ValueError, match="bad step 7"):
        list(train_policy.prefetched(make, range(6, 10)))
    made.clear()
    gen = train_policy.prefetched(make, range(100), depth=2)
    assert next(gen) == (0, 0)
    gen.close()  # stops the thread: it builds no more than the queue's depth past what was taken
    assert len(made) <= 4 and threading.active_count() < 50


def test_registry_takes_a_bare_path_only_where_declared():
    assert registry.parse_spec("bc:runs/policy_object,replan=3") == ("bc", {"path": "runs/policy_object", "replan": 3})
    assert registry.parse_spec("bc:suite=libero_object") == ("bc", {"suite": "libero_object"})
    assert registry.parse_spec("bc") == ("bc", {})
    with pytest.raises(ValueError, match="takes key=value"):
        registry.parse_spec("scripted:notice_prob")
    with pytest.raises(ValueError, match="'path' both bare and as path="):
        registry.parse_spec("bc:a,path=b")
    assert "bc" in registry.names() and os.path.basename(bc.shipped(SUITE)) == "checkpoint"


def test_segments_of_one_episode_are_held_out_together(tmp_path):
    """Demos cut from one episode (attrs task and episode, as train.demos writes them) are held out
    with each other; demos that say nothing are each their own episode."""
    demos = []
    for ep in range(6):
        for seg in range(3):
            x = demo(KETCHUP if seg != 1 else MILK, t=2, seed=ep * 3 + seg)
            x.attrs = {"task": 0, "episode": ep, "segment": seg}
            demos.append(x)
    write_demos(tmp_path / "d", demos, SUITE)
    d = read_demos(str(tmp_path / "d"), SUITE)
    assert len(set(d.groups)) == 6
    for seed in range(5):
        _, _, held = train_policy.split_demos(d, 0.34, seed)
        episodes = {i // 3 for i in held}
        assert len(episodes) == 2 and held == [e * 3 + s for e in sorted(episodes) for s in range(3)]
    plain = dataclasses.replace(d, groups=[])
    assert len(train_policy.split_demos(plain, 0.34, 0)[2]) == 6  # 18 demos, each its own
