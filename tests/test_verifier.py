"""corrector.verifier / tcn / verifiers / checkpoint: masks, online step, registry, round trip."""

import dataclasses
import json
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from corrector import checkpoint, verifiers
from corrector.verifier import FIELDS, INPUT_DIM, MASKS, Inputs

B, T = 3, 11


def inputs(seed=0, b=B, t=T) -> Inputs:
    rng = np.random.default_rng(seed)
    return Inputs(**{k: jnp.asarray(rng.standard_normal((b, t, d)), jnp.float32) for k, d in FIELDS.items()})


def model(name, mask="full", seed=0):
    m = verifiers.make(name, mask=mask, seed=seed)
    rng = np.random.default_rng(7)
    m.encoder.set_normalization(rng.standard_normal(INPUT_DIM), rng.uniform(0.5, 2.0, INPUT_DIM))
    return m


def replace(x: Inputs, fields, seed=1) -> Inputs:
    y = inputs(seed)
    return dataclasses.replace(x, **{f: getattr(y, f) for f in fields})


MASKED = {
    "single_frame": (),
    "agent_view_only": ("wrist", "state", "action"),
    "vision_only": ("state", "action"),
    "state_action_only": ("agent", "wrist"),
    "full": (),
}


@pytest.mark.parametrize("name", ["gru", "tcn"])
@pytest.mark.parametrize("mask", list(MASKS))
def test_masks_zero_exactly_their_inputs(name, mask):
    m = model(name, mask)
    x = inputs()
    z = np.asarray(m.encoder.normalized(x))
    enc = m.encoder
    full = np.asarray((x.concat() - enc.mean[...]) / enc.std[...])
    col = 0
    for f, d in FIELDS.items():
        part, ref = z[..., col : col + d], full[..., col : col + d]
        if f in MASKED[mask]:
            assert (part == 0).all(), f"{mask}: {f} not zeroed"
        else:
            np.testing.assert_array_equal(part, ref)
        col += d
    # Outputs ignore the masked groups and respond to every kept one.
    out = m(x)
    for f in FIELDS:
        moved = m(replace(x, [f]))
        same = all(np.array_equal(a, b) for a, b in zip(out, moved))
        assert same == (f in MASKED[mask]), f"{mask}: output {'changed' if not same else 'ignored'} {f}"


@pytest.mark.parametrize("name", ["gru", "tcn"])
def test_single_frame_has_no_memory(name):
    x = inputs()
    early = dataclasses.replace(x, **{f: getattr(x, f).at[:, :3].set(5.0) for f in FIELDS})  # samples 0..2 changed
    for mask, memory in (("single_frame", False), ("full", True)):
        m = model(name, mask)
        r0, _ = m(x)
        r1, _ = m(early)
        later_changed = not np.allclose(r0[:, 3:], r1[:, 3:])
        assert later_changed == memory, f"{name}/{mask}"


@pytest.mark.parametrize("name", ["gru", "tcn"])
@pytest.mark.parametrize("mask", ["full", "single_frame"])
def test_online_step_equals_sequence_call(name, mask):
    m = model(name, mask)
    x = inputs()
    risk_logit, stage_logits = m(x)
    assert risk_logit.shape == (B, T) and stage_logits.shape == (B, T, 5)
    at = lambda t: jax.tree.map(lambda a: a[:, t], x)
    carry = m.init_carry(at(0))
    risks, stages = [], []
    for t in range(T):
        carry, r, s = m.step(carry, at(t))
        risks.append(r)
        stages.append(s)
    np.testing.assert_allclose(np.stack(risks, 1), jax.nn.sigmoid(risk_logit), atol=1e-5)
    np.testing.assert_allclose(np.stack(stages, 1), jax.nn.softmax(stage_logits), atol=1e-5)
    np.testing.assert_allclose(np.asarray(stages).sum(-1), 1.0, atol=1e-5)


def test_tcn_sees_exactly_its_window():
    m = model("tcn")
    x = inputs()
    w = m.cfg.window
    r0, _ = m(x)
    r1, _ = m(dataclasses.replace(x, state=x.state.at[:, 0].set(9.0)))
    # sample 0 is inside the windows ending at 0 .. w-1 only (and pads those before it)
    changed = ~np.isclose(np.asarray(r0), np.asarray(r1)).all(axis=0)
    np.testing.assert_array_equal(changed, np.arange(T) < w)


def test_registry():
    assert {"gru", "tcn"} <= set(verifiers.names())
    assert type(verifiers.make("corrector.tcn:tcn")).__name__ == "TCNVerifier"  # imported: no opt-in needed
    with pytest.raises(ValueError, match="unknown verifier 'lstm'.*gru"):
        verifiers.make("lstm")
    with pytest.raises(ValueError, match=r"module 'corrector.tcn' registers no variant 'lstm'"):
        verifiers.get("corrector.tcn:lstm")
    with pytest.raises(ValueError, match=r"its module 'nopkg.mod' is not imported.*--allow-module nopkg.mod"):
        verifiers.get("nopkg.mod:lstm")
    with pytest.raises(ValueError, match=r"cannot import module 'nopkg.mod'"):
        verifiers.get("nopkg.mod:lstm", allow_modules=["nopkg.mod"])
    with pytest.raises(TypeError, match=r"write allow_modules=\('nopkg.mod',\)"):
        verifiers.get("nopkg.mod:lstm", allow_modules="nopkg.mod")
    with pytest.raises(ValueError, match="no config field.*'layers'"):
        verifiers.make("gru", layers=2)
    with pytest.raises(ValueError, match="unknown input mask"):
        verifiers.make("gru", mask="wrist_only")
    with pytest.raises(ValueError, match="is taken"):

        @verifiers.register("gru")
        class Other:
            Config = init_carry = step = None

            def __call__(self, x):
                pass


@pytest.mark.parametrize("name,mask", [("gru", "full"), ("tcn", "vision_only")])
def test_checkpoint_round_trip(tmp_path, name, mask):
    m = model(name, mask, seed=3)
    path = checkpoint.save(str(tmp_path / "ck"), m, name, {"threshold": 0.25, "gate": {"tau": 0.5}})
    m2, meta = checkpoint.load(path)
    assert type(m2) is type(m) and m2.cfg == m.cfg
    assert meta["threshold"] == 0.25 and meta["gate"] == {"tau": 0.5} and meta["model"] == name
    np.testing.assert_array_equal(m2.encoder.std[...], m.encoder.std[...])
    x = inputs(5)
    for a, b in zip(m(x), m2(x)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    fresh = verifiers.make(name, mask=mask, seed=3)  # same init, default normalisation: differs
    assert not np.array_equal(np.asarray(fresh(x)[0]), np.asarray(m(x)[0]))


def test_missing_checkpoint_names_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        checkpoint.load(str(tmp_path / "nowhere"))


# A module that would run code on import; with the opt-in it registers a second name for the GRU.
EVIL_MODULE = """
import pathlib
pathlib.Path({marker!r}).write_text("imported")
from corrector import verifiers
from corrector.verifier import Verifier
verifiers.register("evil_gru")(Verifier)
"""


def test_checkpoint_never_imports_the_module_it_names(tmp_path, monkeypatch):
    name = "evil_ckpt_mod"
    marker = tmp_path / "imported"
    (tmp_path / f"{name}.py").write_text(EVIL_MODULE.format(marker=str(marker)))
    monkeypatch.syspath_prepend(str(tmp_path))  # importable, as a module beside a checkpoint on sys.path would be
    monkeypatch.setattr(verifiers, "_REGISTRY", dict(verifiers._REGISTRY))  # forget what the opt-in registers
    m = model("gru", seed=3)
    path = checkpoint.save(str(tmp_path / "ck"), m, f"{name}:evil_gru")
    try:
        with pytest.raises(ValueError) as refused:
            checkpoint.load(path)
        message = str(refused.value)
        assert not marker.exists() and name not in sys.modules
        assert message.startswith(
            f"checkpoint at {path!r} (verifier.json): verifier '{name}:evil_gru' is not registered"
        )
        assert re.search(r"registered: \[.*'gru'.*'tcn'.*\]", message)
        assert f"allow_modules=('{name}',), on a command line --allow-module {name}" in message

        m2, meta = checkpoint.load(path, allow_modules=(name,))  # the caller's explicit opt-in
        assert marker.read_text() == "imported" and meta["model"] == f"{name}:evil_gru"
        x = inputs(5)
        for a, b in zip(m(x), m2(x)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        marker.unlink()
        checkpoint.load(path)  # now imported by the caller: registered, nothing imported again
        assert not marker.exists()
    finally:
        sys.modules.pop(name, None)


@pytest.mark.parametrize(
    "edit, match",
    [
        ({"model": "lstm"}, r"\(verifier.json\): unknown verifier 'lstm'; registered: \[.*'gru'"),
        ({"model": 3}, r"needs \"model\" \(a variant name\)"),
        (
            {"config": {"allow_modules": ["evil_ckpt_mod"]}},
            r"\"config\" holds \['allow_modules'\], which are not Config",
        ),
    ],
    ids=["unregistered", "not-a-name", "config-sets-allow-modules"],
)
def test_checkpoint_metadata_is_checked(tmp_path, edit, match):
    path = checkpoint.save(str(tmp_path / "ck"), model("gru"), "gru")
    meta_path = tmp_path / "ck" / checkpoint.META
    meta = json.loads(meta_path.read_text())
    if "config" in edit:
        meta["config"].update(edit["config"])
    else:
        meta.update(edit)
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=match):
        checkpoint.load(path)
