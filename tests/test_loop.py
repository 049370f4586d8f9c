"""The closed loop with the embedded stand-in VLA: in-process and over a real loopback websocket,
policy failures that end one episode while the rest of the batch finishes, and the `Monitor` and
`Observer` base classes' contracts (a monitor with only `__call__` runs with refill; an observer
needs `reset_worlds` for it)."""

import numpy as np
import pytest

from corrector import hooks, loop, prompts
from corrector.policy.client import WebsocketPolicy
from corrector.policy.scripted import ScriptedConfig, ScriptedPolicy
from corrector.policy.server import serve
from corrector.stages import Stage

CFG = loop.LoopConfig(max_steps=140)
SEEDS = np.array([0, 1])


@pytest.fixture(scope="module")
def in_process(object_env):
    return loop.run_episodes(object_env, ScriptedPolicy(), SEEDS, ["clean", "clean"], CFG)


def test_no_assist_solves_clean_episodes(in_process):
    assert [r.success for r in in_process] == [True, True]
    assert all(r.steps < CFG.max_steps and r.triggers == [] and r.recovery_actions == 0 for r in in_process)
    assert in_process[0].perturbation == {"target_shift": {"outcome": "off"}, "goal_shift": {"outcome": "off"}}


def test_websocket_gives_the_same_episodes(object_env, in_process):
    with serve(ScriptedPolicy(), "127.0.0.1", 0) as server, WebsocketPolicy(port=server.port, connections=2) as pol:
        assert pol.needs_privileged and pol.metadata["needs_images"] is False
        remote = loop.run_episodes(object_env, pol, SEEDS, ["clean", "clean"], CFG)
    assert [r.as_dict() for r in remote] == [r.as_dict() for r in in_process]


class _FailsFor:
    """Wraps a policy; the request of episode `bad` fails from step `after` on."""

    def __init__(self, inner, bad, after):
        self.inner, self.bad, self.after = inner, bad, after
        self.metadata = inner.metadata
        self.last_errors = {}

    def infer_batch(self, obs_list):
        out = self.inner.infer_batch(obs_list)
        self.last_errors = {}
        for j, o in enumerate(obs_list):
            if int(o["privileged/episode"]) == self.bad and int(o["privileged/t"]) >= self.after:
                out[j] = np.nan
                self.last_errors[j] = "policy reply has shape (10, 8); expected (H, 7)"
        return out


def test_a_failed_reply_ends_only_that_episode(object_env):
    recs = loop.run_episodes(object_env, _FailsFor(ScriptedPolicy(), bad=1, after=10), SEEDS, ["clean", "clean"], CFG)
    assert recs[0].success and recs[0].policy_error is None
    assert not recs[1].success and "expected (H, 7)" in recs[1].policy_error
    assert recs[1].steps == 10


def test_scripted_policy_misses_a_target_moved_mid_stage_and_recovers_when_told(object_env):
    """Latching: with the target shifted while the hand descends (and no chance glances), the
    stand-in closes on nothing and carries on; a recovery prompt naming the grasp makes it
    re-perceive and succeed."""

    class Once(hooks.Monitor):
        """Monitor that fires once, at step `at`, routing to GRASP."""

        def __init__(self, at):
            self.at, self.fired = at, False

        def __call__(self, env, state, t):
            fire = np.zeros(env.nworld, bool)
            if t >= self.at and not self.fired:
                fire[:], self.fired = True, True
            return fire, np.full(env.nworld, int(Stage.GRASP)), None

    from envs_mjx import perturb

    pcfg = perturb.PerturbConfig(target_window=(16, 17))  # mid-descent for these seeds
    blind = ScriptedConfig(notice_prob=0.0)
    plain = loop.run_episodes(object_env, ScriptedPolicy(blind), SEEDS, ["target_shift"] * 2, CFG, perturb_cfg=pcfg)
    assert all(r.perturbation["target_shift"]["outcome"] == "applied" for r in plain)
    assert not any(r.success for r in plain)
    helped = loop.run_episodes(
        object_env,
        ScriptedPolicy(blind),
        SEEDS,
        ["target_shift"] * 2,
        loop.LoopConfig(max_steps=200),
        monitor=Once(40),
        perturb_cfg=pcfg,
    )
    assert all(r.success for r in helped), [r.as_dict() for r in helped]
    assert all(r.triggers == [{"step": 40, "stage": "GRASP"}] and r.recovery_actions > 0 for r in helped)


def test_scripted_policy_reads_the_recovery_directive():
    q = "pick up the alphabet soup and place it in the basket"
    p = prompts.recovery_prompt(q, prompts.RecoveryRecord(Stage.PLACE, "alphabet soup", "basket"))
    assert p.startswith(q + " Immediate recovery: ")
    assert prompts.parse(p) == (q, Stage.PLACE)
    assert prompts.parse(q) == (q, None)
    with pytest.raises(ValueError, match="already contains"):
        prompts.recovery_prompt(p, prompts.RecoveryRecord(Stage.MOVE, "a", "b"))


def test_scripted_policy_without_privileged_state_is_a_clear_error():
    with pytest.raises(ValueError, match="needs privileged state"):
        ScriptedPolicy().infer_batch([{"observation/state": np.zeros(8, np.float32), "prompt": "x"}])


def test_a_replans_views_are_the_rows_it_asks_for_gathered_in_padded_sizes():
    import jax.numpy as jnp

    from corrector.policy import bucket

    assert [bucket(n) for n in (0, 1, 2, 3, 8, 9)] == [1, 1, 2, 4, 8, 16] and bucket(3, least=8) == 8
    views = jnp.asarray(np.random.default_rng(0).integers(0, 255, (13, 4, 4, 3), dtype=np.uint8))
    for idx in ([5], [0, 12], [1, 2, 3, 7, 9], list(range(13)), [12, 3, 3]):
        idx = np.asarray(idx)
        got = loop._rows(views, idx)
        assert got.dtype == np.uint8 and isinstance(got, np.ndarray)
        np.testing.assert_array_equal(got, np.asarray(views)[idx])


@pytest.mark.slow  # eval.bench's privileged keys come from a built env
def test_scripted_policy_compiles_once_per_batch_bucket():
    """Batches of 3, 5 and 7 requests share the 8-row bucket (one plan compilation), and a
    request's chunk does not depend on the batch it came in."""
    from corrector.policy import scripted
    from eval.bench import _add_privileged

    obs = [
        {"observation/state": np.zeros(8, np.float32), "prompt": "pick up the alphabet soup and place it in the basket"}
        for _ in range(7)
    ]
    _add_privileged(obs, np.random.default_rng(0))
    assert [scripted.bucket(n) for n in (1, 8, 9, 1500)] == [8, 8, 16, 2048]
    chunks = {}
    p = ScriptedPolicy()
    for n in (3, 5, 7):
        for i, o in enumerate(obs[:n]):
            o["privileged/episode"], o["privileged/t"] = np.int64(100 * n + i), np.int32(0)
        chunks[n] = p.infer_batch(obs[:n])
        assert chunks[n].shape == (n, 10, 7)
    assert p.traces == 1
    np.testing.assert_array_equal(chunks[3], chunks[7][:3])


def test_refill_refuses_what_it_cannot_restart():
    import types

    loop_mod = loop
    env = types.SimpleNamespace(nworld=2)
    with pytest.raises(ValueError, match="observers need one episode per world.*Observer define no reset_worlds"):
        loop_mod.run_episodes(env, None, [0, 1, 2], ["clean"] * 3, observers=[hooks.Observer()])

    class Restarts(hooks.Observer):
        def reset_worlds(self, env, state, mask):
            pass

    episodes = loop_mod._Episodes.check(2, [0, 1, 2], ["clean"] * 3, None, None, [Restarts()])
    assert len(episodes) == 3  # an observer that restarts worlds runs with refill
    with pytest.raises(TypeError, match="is not a corrector.hooks.Monitor"):
        loop_mod.run_episodes(env, None, [0, 1, 2], ["clean"] * 3, monitor=lambda env, state, t: None)
    with pytest.raises(ValueError, match=r"expected \(2,\) or more"):
        loop_mod.run_episodes(env, None, [0], ["clean"])
    assert loop_mod.refill_period(loop_mod.LoopConfig(), types.SimpleNamespace(period=4)) == 4
    assert loop_mod.refill_period(loop_mod.LoopConfig(monitor_every=2), types.SimpleNamespace(period=3)) == 6


class _Still:
    """A policy that holds still (zero chunks, no images or privileged keys) and keeps the prompts it saw."""

    metadata = {"needs_images": False}
    last_errors: dict = {}

    def __init__(self):
        self.prompts = []

    def infer_batch(self, obs_list):
        self.prompts += [o["prompt"] for o in obs_list]
        return np.zeros((len(obs_list), 10, 7), np.float32)


def test_the_observer_base_class_adds_no_record_fields_and_has_no_refill_default():
    ob = hooks.Observer()
    assert ob.record(0) == {} and not hasattr(ob, "reset_worlds")
    assert loop.EpisodeRecord(0, "clean", True, 5, {}, [], 0).onsets == []  # without an OnsetObserver


def test_the_monitor_base_class_defaults_every_hook_but_call():
    mon = hooks.Monitor()
    assert mon.period == 1
    assert mon.reset(None, None) is None and mon.reset_worlds(None, None, np.ones(2, bool)) is None
    assert mon.on_step(None, None, np.zeros(2, bool), np.zeros((2, 7))) is None
    with pytest.raises(NotImplementedError, match=r"Monitor must implement __call__\(env, state, t\)"):
        mon(None, None, 2)


@pytest.mark.slow
def test_a_monitor_with_only_call_refills_in_phase(object_env):
    """A stateless monitor that triggers at every call: the base class supplies reset, reset_worlds,
    on_step and period, so it runs with refill; the refilled episode's trigger lands at its own
    step 2 (its sampling in phase) and, without a context, the recovery prompt is the routed
    stage's directive with the scene's names."""

    class Always(hooks.Monitor):
        def __call__(self, env, state, t):
            n = env.nworld
            return np.ones(n, bool), np.full(n, int(Stage.UNKNOWN_FAILURE)), None

    # Per episode: steps 1-2 normal, trigger at step 2, steps 3-4 recovery, steps 5-7 normal: the
    # cap of 5 normal steps ends it at step 7. Episode 2 starts in world 0 at the refill at t = 8.
    cfg = loop.LoopConfig(max_steps=5, recovery_budget=2, max_interventions=1)
    policy, refills, timing = _Still(), [], {}
    recs = loop.run_episodes(
        object_env,
        policy,
        [0, 1, 2],
        ["clean"] * 3,
        cfg,
        monitor=Always(),
        timing=timing,
        on_refill=lambda worlds, episodes: refills.append((worlds.tolist(), episodes.tolist())),
    )
    assert refills == [([0], [2])]
    assert [r.seed for r in recs] == [0, 1, 2]
    for r in recs:
        assert (r.success, r.steps, r.recovery_actions, r.policy_error) == (False, 7, 2, None)
        assert r.triggers == [{"step": 2, "stage": "UNKNOWN_FAILURE"}]
    assert timing["steps"] == 15
    q = object_env.scene.task.language
    recovery = prompts.recovery_prompt(q, prompts.RecoveryRecord(Stage.UNKNOWN_FAILURE, "alphabet soup", "basket"))
    assert policy.prompts.count(recovery) == 3 and set(policy.prompts) == {q, recovery}
