"""corrector.learned.LearnedMonitor: per-world online verifier -> gate -> recovery records."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from corrector import checkpoint, gate, learned, loop, verifiers
from corrector.features import featurize
from corrector.stages import Stage
from corrector.verifier import Inputs

N = 3


class FakeEnv:
    """What the monitor reads from an Env: nworld, scene names, observe(images="verifier")."""

    nworld = N
    scene = types.SimpleNamespace(target="alphabet_soup_1", goal_owner="basket_1", goal="basket_1")

    def __init__(self):
        self.rng = np.random.default_rng(0)
        self.frames = []

    def observe(self, state, images=None):
        assert images == "verifier"
        obs = {
            "agentview": self.rng.integers(0, 256, (N, 112, 112, 3), dtype=np.uint8),
            "wrist": self.rng.integers(0, 256, (N, 112, 112, 3), dtype=np.uint8),
            "state": self.rng.standard_normal((N, 8)).astype(np.float32),
        }
        self.frames.append(obs)
        return obs


def monitor(meta=None, risk_bias=None, stage=None):
    m = verifiers.make("gru", seed=1)
    if risk_bias is not None:
        m.heads.risk.bias[...] = jnp.full(1, risk_bias)
        m.heads.risk.kernel[...] = jnp.zeros_like(m.heads.risk.kernel[...])
    if stage is not None:
        m.heads.stage.bias[...] = 20.0 * jax.nn.one_hot(int(stage), 5)
    return learned.LearnedMonitor(m, {"sample_every": 2, **(meta or {})}, FakeEnv())


def run(mon, env, calls, executed):
    mon.reset(env, None)
    out = []
    for c in range(calls):
        t = 2 * (c + 1)
        mon.on_step(env, None, np.zeros(N, bool), executed=executed[c])
        out.append(mon(env, None, t) + (np.asarray(mon.risk),))
    return out


def test_online_outputs_equal_the_sequence_call_per_world():
    mon, env = monitor(), FakeEnv()
    executed = np.random.default_rng(1).uniform(-1, 1, (6, N, 7)).astype(np.float32)
    out = run(mon, env, 6, executed)
    seq = Inputs(
        agent=featurize(np.stack([f["agentview"] for f in env.frames], 1)),
        wrist=featurize(np.stack([f["wrist"] for f in env.frames], 1)),
        state=jnp.stack([f["state"] for f in env.frames], 1),
        action=jnp.asarray(executed.swapaxes(0, 1)),
    )
    risk_logit, _ = mon.model(seq)
    np.testing.assert_allclose(np.stack([o[3] for o in out], 1), jax.nn.sigmoid(risk_logit), atol=1e-5)


def test_sustained_risk_triggers_after_k_samples_with_routed_records():
    mon, env = monitor(risk_bias=10.0, stage=Stage.GRASP), FakeEnv()
    out = run(mon, env, 16, np.zeros((16, N, 7), np.float32))
    fired = [c for c, (trig, _, _, _) in enumerate(out) if trig.any()]
    cfg = gate.GateConfig()
    # k = 4 samples, then 10 samples of cooldown while the streak refills -> calls 3 and 14
    assert fired == [cfg.k - 1, cfg.k + cfg.cooldown]
    trig, route, ctx, _ = out[3]
    assert trig.all() and (route == Stage.GRASP).all()
    assert ctx[0].stage == Stage.GRASP and ctx[0].object == "alphabet soup" and ctx[0].goal == "basket"
    assert ctx[0].failure == ""
    assert out[2][2] == [None] * N


def test_stored_gate_interval_and_override():
    mon, env = monitor(meta={"gate": {"tau": 0.4, "k": 2, "cooldown": 0, "interval": 4}}, risk_bias=10.0), FakeEnv()
    out = run(mon, env, 8, np.zeros((8, N, 7), np.float32))
    assert mon.gate_cfg.interval == 4
    # gate samples at t 4, 8, 12, 16 (calls 1, 3, 5, 7); k = 2, the streak restarts after a trigger -> t 8, 16
    assert [c for c, o in enumerate(out) if o[0].any()] == [3, 7]
    override = learned.LearnedMonitor(mon.model, mon.meta, env, gate.GateConfig(tau=1.0))
    assert override.gate_cfg.tau == 1.0


def test_band_gates_on_its_exceedance_at_each_worlds_episode_step():
    from corrector.calibrate import Band

    # risk is constant sigmoid(0) = 0.5; the band is 0.9 before env step 8 and 0.1 from it on
    band = Band(edges=[0.0, 8.0, 100.0], mean=[0.9, 0.1], std=[1.0, 1.0], multiplier=0.0)
    meta = {"gate": {"tau": 0.5, "k": 1, "cooldown": 0, "interval": 2}, "band": band.as_dict()}
    mon, env = monitor(meta=meta, risk_bias=0.0), FakeEnv()
    out = run(mon, env, 6, np.zeros((6, N, 7), np.float32))
    assert [c for c, o in enumerate(out) if o[0].all()] == [3, 4, 5]  # env steps 8, 10, 12
    # a world refilled at loop step 12 restarts its clock: below the band again until its step 8
    mon.reset_worlds(env, None, np.array([True, False, False]))
    for t in (14, 16, 18, 20):
        mon.on_step(env, None, np.zeros(N, bool), executed=np.zeros((N, 7), np.float32))
        trig = mon(env, None, t)[0]
        assert trig[1:].all() and trig[0] == (t >= 20), t  # world 0: episode steps 2, 4, 6, 8


def test_errors_say_what_to_do(tmp_path):
    mon, env = monitor(), FakeEnv()
    mon.reset(env, None)
    with pytest.raises(RuntimeError, match="on_step\\(env, state, success, executed\\)"):
        mon(env, None, 2)
    mon.reset(env, None)
    mon.on_step(env, None, np.zeros(N, bool), np.zeros((N, 7), np.float32))
    mon(env, None, 2)
    with pytest.raises(ValueError, match="monitor_every=2"):
        mon(env, None, 6)
    with pytest.raises(FileNotFoundError, match="missing_run"):
        learned.LearnedMonitor.load(str(tmp_path / "missing_run"), env)


@pytest.mark.slow
def test_learned_prompt_in_the_closed_loop(object_env, tmp_path):
    """A checkpoint whose risk is always high triggers recovery at the 4th monitor call of each world."""
    from corrector.policy.scripted import ScriptedPolicy

    m = verifiers.make("gru")
    m.heads.risk.bias[...] = jnp.full(1, 10.0)
    m.heads.stage.bias[...] = 20.0 * jax.nn.one_hot(int(Stage.ALIGN), 5)
    path = checkpoint.save(str(tmp_path / "ck"), m, "gru", {"sample_every": 2, "gate": {"interval": 2}})
    mon = learned.LearnedMonitor.load(path, object_env)
    recs = loop.run_episodes(
        object_env, ScriptedPolicy(), np.array([0, 1]), ["clean", "clean"], loop.LoopConfig(max_steps=12), monitor=mon
    )
    for r in recs:
        assert r.triggers[0] == {"step": 8, "stage": "ALIGN"}
    assert mon.carry.shape == (2, 64) and np.asarray(mon.risk).min() > 0.99
