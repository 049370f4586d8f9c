"""Benchmarks. Figures go to docs/BENCHMARKS.md with the command and the machine.

    python -m eval.bench env --suite libero_object --worlds 4096 --steps 200 [--render none|policy|schedule]
    python -m eval.bench env --suite libero_object --worlds 4096 --devices 1,2,4,8 --render schedule
    python -m eval.bench libero --suite libero_object --worlds 8192 --steps 50 [--render schedule] [--profile]
    python -m eval.bench controller --suite libero_object --worlds 16 --steps 40
    python -m eval.bench policy --transport inprocess --batch 1024 --iters 20 [--policy noop]
    python -m eval.bench policy --transport websocket --batch 64 --connections 8 [--policy noop]
    python -m eval.bench verifier [--batch 1] [--calls 1000] [--model gru] [--checkpoint runs/object]
    python -m eval.bench bctrain --batch 128 --image-size 112 --steps 50 [--model-config '{"hidden": 256}']

`env`: batched env steps per second with random LIBERO actions. --render policy adds both policy
cameras at 256x256 every 5 steps (the replan interval); --render schedule adds, on top, both
verifier cameras at 112x112 every 2 steps (the paper's schedule). Prints one JSON line last.
`--devices 1,2,4` runs each count of local devices (`Env(devices=...)`, worlds split over a mesh)
with --worlds worlds per device (weak scaling) and reports the scaling efficiency against the first
count: throughput(D) / (D / D0 x throughput(D0)).

`policy`: frozen-policy transport, `infer_batch` over B openpi LIBERO observations (two 224x224x3
images, state (8,), prompt), in-process or through our websocket server on 127.0.0.1 (run in this
process, so client and server share the CPU). Prints requests/s, p50/p95 batch latency, JSON last.

`bctrain`: training steps per second of the learned policy (`corrector.policy.bc`, the default
network unless --model-config) as `train.policy` runs them: each step a host batch of --batch
samples (two views at --image-size px, uint8, state, prompt tokens, a 10 x 7 chunk) gathered from a
host array and fed to the jitted AdamW step with random shifts; after --warmup steps, --steps timed
ones (synchronised at the end). Weights and pixel values do not change the cost.

`verifier`: one online step of the Learned Verifier (carry in, risk and stage probabilities on the
host) for B environments, p50/p95 over --calls calls after a warm-up; from features, and from the
two 112x112 uint8 views (featurizer included). B = 1 is the single-environment figure; --batch 4096
the GPU one. Weights do not change the cost, so a fresh --model serves unless --checkpoint is given.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import jax
import jax.numpy as jnp

from corrector.gate import SAMPLE_EVERY
from envs_mjx import cli

POLICY_RES, POLICY_EVERY = 256, 5  # openpi renders 256 and replans every 5 actions
PROFILE_REPEATS = 5  # timed calls of each profiled part
VERIFIER_RES, VERIFIER_EVERY = 112, SAMPLE_EVERY  # verifier windows are sampled every 2 env steps


def overflow_names(data) -> dict:
    """MJX-Warp's per-world overflow bitmask -> {flag name: worlds with it set}. LS_ITERATIONS /
    ITERATIONS mean the solver hit its iteration cap (a quality flag); the others mean dropped
    contacts or constraints and invalidate a run."""
    flags = getattr(data._impl, "overflow", None)
    if flags is None:
        return {}
    import numpy as np
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    flags = np.asarray(flags)
    out = {}
    for m in OverflowType:
        if m.value and (m.value & (m.value - 1)) == 0:  # single bits only
            k = int(((flags & m.value) != 0).sum())
            if k:
                out[m.name] = k
    return out


def bench_env(suite: str, task: int, worlds: int, steps: int, render: str, devices=None) -> dict:
    from envs_mjx import scene, suites
    from envs_mjx.env import Env

    env = Env(scene.build_scene(suites.load(suite, task)), nworld=worlds, devices=devices)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(worlds))
    act_key = jax.random.PRNGKey(1)

    def actions(t):
        a = 0.5 * jax.random.uniform(jax.random.fold_in(act_key, t), (worlds, 7), minval=-1, maxval=1)
        return a.at[:, 6].set(jnp.where(t % 40 < 20, -1.0, 1.0))

    actions = jax.jit(actions)

    def run(n_steps, state):
        out = None
        for t in range(n_steps):
            state = env.step(state, actions(t))
            if render in ("policy", "schedule") and t % POLICY_EVERY == 0:
                out = env.render(state, POLICY_RES)
            if render == "schedule" and t % VERIFIER_EVERY == 0:
                out = env.render(state, VERIFIER_RES)
        jax.block_until_ready(state.data.qpos)
        if out is not None:
            jax.block_until_ready(out)
        return state

    t0 = time.time()
    state = env.reset(keys)
    jax.block_until_ready(state.data.qpos)
    reset_s = time.time() - t0
    t0 = time.time()
    state = run(max(POLICY_EVERY * VERIFIER_EVERY, 2), state)  # compiles step, actions and renders
    compile_s = time.time() - t0
    t0 = time.time()
    state = run(steps, state)
    wall = time.time() - t0
    overflow = overflow_names(state.data)
    return {
        "bench": "env",
        "suite": suite,
        "task": task,
        "worlds": worlds,
        "steps": steps,
        "render": render,
        "env_steps_per_s": worlds * steps / wall,
        "wall_s": wall,
        "reset_and_compile_s": reset_s,
        "step_compile_s": compile_s,
        "overflow_flags": overflow,
        "device": str(jax.devices()[0]),
        "device_kind": jax.devices()[0].device_kind,
        "devices": len(devices) if devices else 1,
    }


#: Physics settings ``bench libero`` can override (LIBERO's: Newton, 100 iterations, 50 line-search
#: iterations, elliptic cones).
SOLVER_SETTINGS = ("iterations", "ls_iterations", "cone")


def _libero_model(suite: str, task: int, settings: dict):
    import mujoco

    from envs_mjx import libero_scene

    scene = libero_scene.build(suite, task)
    m = scene.model
    for key, value in settings.items():
        if value is None:
            continue
        if key == "cone":
            m.opt.cone = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC, "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}[
                value
            ]
        else:
            setattr(m.opt, key, int(value))
    return scene, m


def bench_libero(
    suite: str,
    task: int,
    worlds: int,
    steps: int,
    render: str,
    settings: dict,
    profile: bool,
    arm_dynamics: str = "tree",
    policy_samples: int | None = None,
    box_box: str = "primitive",
) -> dict:
    """Env steps/s on LIBERO's own scene (``envs_mjx.libero_scene``): LIBERO's initial states
    (episode e from state e mod 50), random OSC_POSE actions through ``envs_mjx.osc.step`` (25
    substeps of 2 ms, torques recomputed every substep), renders as :func:`bench_env`'s. With
    ``profile``, also the time of the step's parts over the same batch: one ``mjx.forward``, one
    ``mjx.step`` (its own forward + integration), the controller maths, each x25 per env step.
    ``policy_samples``: samples per pixel and axis of the policy views (default LIBERO's 2 x 2;
    the verifier views take 1). ``box_box``: MJX-Warp's box-box contacts (``replay.warp_model``)."""
    import numpy as np
    from mujoco import mjx

    from envs_mjx import libero_data, libero_obs, osc, warp_graphs

    scene, m = _libero_model(suite, task, settings)
    states = libero_data.init_states(suite, scene.stem)
    states = states[np.arange(worlds) % len(states)]
    cfg = osc.OSCConfig(arm_dynamics=arm_dynamics)
    consts = osc.model_consts(m, cfg)
    from envs_mjx.replay import NACONMAX, NJMAX, warp_model  # LIBERO's scenes' contact buffers, per world

    mx = warp_model(m, box_box).tree_replace({"opt._impl.warn_overflow": 0})

    @jax.jit
    def reset(states):
        d = jax.vmap(lambda _: mjx.make_data(m, impl="warp", naconmax=NACONMAX * worlds, njmax=NJMAX))(
            jnp.arange(worlds)
        )
        s = states.astype(d.qpos.dtype)
        d = d.replace(time=s[:, 0], qpos=s[:, 1 : 1 + m.nq], qvel=s[:, 1 + m.nq :])
        d = jax.vmap(lambda d: mjx.forward(mx, d))(d)
        return d, jax.vmap(lambda d: osc.libero_reset(cfg, consts, mx, d))(d)

    # donated: the step's outputs reuse its inputs' buffers, so Warp replays one CUDA graph
    step = jax.jit(jax.vmap(lambda d, c, a: osc.step(mx, d, c, a, cfg, consts)), donate_argnums=(0, 1))
    act_key = jax.random.PRNGKey(1)

    @jax.jit
    def actions(t):
        a = 0.5 * jax.random.uniform(jax.random.fold_in(act_key, t), (worlds, 7), minval=-1, maxval=1)
        return a.at[:, 6].set(jnp.where(t % 40 < 20, -1.0, 1.0))

    renderers = {}
    if render in ("policy", "schedule"):
        obs_cfg = libero_obs.ObsConfig(resolution=POLICY_RES)
        if policy_samples is not None:
            obs_cfg = dataclasses.replace(obs_cfg, samples_per_pixel=policy_samples)
        renderers[POLICY_EVERY] = libero_obs.Renderer(m, worlds, obs_cfg)
    if render == "schedule":
        renderers[VERIFIER_EVERY] = libero_obs.Renderer(
            m, worlds, libero_obs.ObsConfig(resolution=VERIFIER_RES, samples_per_pixel=1)
        )

    def run(n, d, c):
        out = None
        for t in range(n):
            d, c = step(d, c, actions(t))
            for every, r in renderers.items():
                if t % every == 0:
                    out = r(mx, d)
        jax.block_until_ready(d.qpos)
        if out is not None:
            jax.block_until_ready(out)
        return d, c

    t0 = time.time()
    d, c = jax.block_until_ready(reset(jnp.asarray(states)))
    reset_s = time.time() - t0
    contacts0 = int(np.asarray(d._impl.nacon).ravel()[0])
    t0 = time.time()
    d, c = run(max(POLICY_EVERY * VERIFIER_EVERY, 2), d, c)
    compile_s = time.time() - t0
    warp_graphs.cap()
    t0 = time.time()
    d, c = run(steps, d, c)
    wall = time.time() - t0
    out = {
        "bench": "libero",
        "suite": suite,
        "task": task,
        "scene": scene.stem,
        "worlds": worlds,
        "steps": steps,
        "render": render,
        "settings": {k: v for k, v in settings.items() if v is not None} or "LIBERO's",
        "box_box": box_box,
        "arm_dynamics": arm_dynamics,
        "policy_samples_per_pixel": obs_cfg.samples_per_pixel if render != "none" else None,
        "env_steps_per_s": worlds * steps / wall,
        "wall_s": wall,
        "reset_and_compile_s": reset_s,
        "step_compile_s": compile_s,
        "contacts_per_world_at_init": contacts0 / worlds,
        "contacts_per_world_now": int(np.asarray(d._impl.nacon).ravel()[0]) / worlds,
        "overflow_flags": overflow_names(d),
        "device": str(jax.devices()[0]),
        "device_kind": jax.devices()[0].device_kind,
    }
    if profile:
        # each part 25 times (one env step's worth) inside one jit, so its buffers stay put and
        # Warp replays one graph: from the host, every call would capture a new one
        def repeat(part):
            def body(_, dc):
                return part(*dc)

            return jax.jit(jax.vmap(lambda d, c: jax.lax.fori_loop(0, cfg.substeps, body, (d, c))))

        parts = {
            "forward": repeat(lambda d, c: (mjx.forward(mx, d), c)),
            "step": repeat(lambda d, c: (mjx.step(mx, d), c)),
            "controller": repeat(lambda d, c: (d.replace(ctrl=osc.control(cfg, consts, mx, d, c)[0]), c)),
        }
        for name, fn in parts.items():
            jax.block_until_ready(fn(d, c))
            t0 = time.time()
            for _ in range(PROFILE_REPEATS):
                r = fn(d, c)
            jax.block_until_ready(r)
            out[f"profile_{name}_ms_per_env_step"] = (time.time() - t0) / PROFILE_REPEATS * 1000
        out["profile_env_step_ms"] = wall / steps * 1000
    return out


def bench_controller(suite: str, task: int, worlds: int, steps: int, seed: int = 0) -> dict:
    """How well commanded eef displacements are achieved: random translation actions (|a| <= 1 per
    axis, gripper open), error between commanded (0.05 m x a) and achieved grip-site displacement
    over each control step; also the rotation error for random rotation actions (|a| <= 0.3)."""
    import numpy as np

    from envs_mjx import robot, rotations, scene, suites
    from envs_mjx.env import Env

    env = Env(scene.build_scene(suites.load(suite, task)), nworld=worlds)
    state = env.reset(jax.vmap(jax.random.PRNGKey)(jnp.arange(worlds)))
    rng = np.random.default_rng(seed)
    cfg = robot.ControllerConfig()
    pos_err, rot_err, cmd_norm = [], [], []
    home = np.asarray(env.privileged(state).eef_pos)
    for _ in range(steps):
        a = np.zeros((worlds, 7), np.float32)
        a[:, :3] = rng.uniform(-1, 1, (worlds, 3))
        a[:, 3:6] = rng.uniform(-0.3, 0.3, (worlds, 3))
        p0 = env.privileged(state)
        eef = np.asarray(p0.eef_pos)
        a[:, :3] -= np.clip((eef - home) / cfg.pos_scale, -1, 1) * 0.5  # stay near the workspace centre
        a[:, :3] = np.clip(a[:, :3], -1, 1)
        state = env.step(state, jnp.asarray(a))
        p1 = env.privileged(state)
        d = np.asarray(p1.eef_pos) - eef
        cmd = cfg.pos_scale * a[:, :3]
        pos_err.append(np.linalg.norm(d - cmd, axis=1))
        cmd_norm.append(np.linalg.norm(cmd, axis=1))
        r_cmd = np.asarray(rotations.axisangle_to_mat(jnp.asarray(cfg.rot_scale * a[:, 3:6]))) @ np.asarray(p0.eef_mat)
        rot_err.append(
            np.linalg.norm(np.asarray(jax.vmap(rotations.rot_error)(jnp.asarray(r_cmd), p1.eef_mat)), axis=1)
        )
    pe, re, cn = map(np.concatenate, (pos_err, rot_err, cmd_norm))
    return {
        "bench": "controller",
        "suite": suite,
        "task": task,
        "worlds": worlds,
        "steps": steps,
        "pos_err_mean_m": float(pe.mean()),
        "pos_err_p95_m": float(np.percentile(pe, 95)),
        "commanded_mean_m": float(cn.mean()),
        "rot_err_mean_rad": float(re.mean()),
        "rot_err_p95_rad": float(np.percentile(re, 95)),
        "device_kind": jax.devices()[0].device_kind,
    }


def bench_policy(policy: str, transport: str, batch: int, iters: int, connections: int) -> dict:
    """Time `infer_batch` over `batch` LIBERO observations, `iters` times after one warm-up batch (which
    also opens the websocket connections)."""
    import contextlib
    import os

    import numpy as np

    from corrector.policy import registry, wire
    from corrector.policy.client import WebsocketPolicy
    from corrector.policy.server import serve

    rng = np.random.default_rng(0)
    # One image pair for every row: encoding cost does not depend on pixel values.
    image, wrist = (rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(2))
    obs = [
        {
            "observation/image": image,
            "observation/wrist_image": wrist,
            "observation/state": rng.standard_normal(8).astype(np.float32),
            "prompt": "put the bowl on the plate",
        }
        for _ in range(batch)
    ]
    embedded = registry.from_spec(policy)
    if embedded.metadata.get("needs_privileged"):
        _add_privileged(obs, rng)
    with contextlib.ExitStack() as stack:
        if transport == "websocket":
            server = stack.enter_context(serve(embedded, "127.0.0.1", 0))
            pol = stack.enter_context(WebsocketPolicy(port=server.port, connections=connections))
        else:
            pol = embedded
        pol.infer_batch(obs)
        lat, failed = [], 0
        for it in range(iters):
            for o in obs:  # a stateful policy sees its episodes advance by one replan interval
                if "privileged/t" in o:
                    o["privileged/t"] = np.int32(POLICY_EVERY * (it + 1))
            t0 = time.perf_counter()
            pol.infer_batch(obs)
            lat.append(time.perf_counter() - t0)
            failed += len(pol.last_errors)
    lat_ms = 1000 * np.array(lat)
    return {
        "bench": "policy",
        "policy": policy,
        "transport": transport,
        "batch": batch,
        "iters": iters,
        "connections": connections if transport == "websocket" else None,
        "requests_per_s": batch * iters / sum(lat),
        "batch_p50_ms": float(np.percentile(lat_ms, 50)),
        "batch_p95_ms": float(np.percentile(lat_ms, 95)),
        "failed_rows": failed,
        "request_bytes": len(wire.packb(obs[0])),
        "cpus": os.cpu_count(),
    }


def bench_bc_train(batch: int, image_size: int, steps: int, warmup: int, model_config: str) -> dict:
    import json

    import numpy as np
    from flax import nnx

    from corrector.policy import bc
    from train import policy as train_policy

    bcfg = bc.BCConfig.from_dict(json.loads(model_config))
    bc.view_pool(image_size, bcfg.image_size, bcfg.pool)  # ValueError for a size the network does not take
    cfg = train_policy.TrainConfig(batch=batch, steps=steps + warmup)
    model = bc.BCModel(bcfg, vocab_size=256, rngs=nnx.Rngs(0))
    optimizer = train_policy.optimizer_for(model, cfg)
    rng = np.random.default_rng(0)
    pool = 4 * batch  # a host array to gather from, as train.policy gathers from the demos
    views = [rng.integers(0, 256, (pool, image_size, image_size, 3), dtype=np.uint8) for _ in range(2)]
    tokens = rng.integers(1, 256, (pool, 24)).astype(np.int32)
    tokens = np.pad(tokens, ((0, 0), (0, bcfg.max_tokens - 24)))
    state = rng.standard_normal((pool, 8)).astype(np.float32)
    actions = rng.uniform(-1, 1, (pool, bcfg.chunk, 7)).astype(np.float32)
    shift = round(cfg.shift * image_size / bcfg.image_size)
    key = jax.random.PRNGKey(0)
    train_step = train_policy.stepper(model, optimizer)

    def step(i, key):
        f = np.random.default_rng(i).integers(0, pool, batch)
        b = {
            "images_agent": views[0][f],
            "images_wrist": views[1][f],
            "state": state[f],
            "tokens": tokens[f],
            "actions": actions[f],
            "mask": np.ones((batch, bcfg.chunk), np.float32),
        }
        return train_step(key, b, shift, cfg.gripper_weight, cfg.photometric)

    t0 = time.perf_counter()
    key, m = step(0, key)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    for i in range(1, warmup):
        key, m = step(i, key)
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for i in range(steps):
        key, m = step(warmup + i, key)
    jax.block_until_ready(m)
    dt = time.perf_counter() - t0
    return {
        "bench": "bctrain",
        "batch": batch,
        "image_size": image_size,
        "steps": steps,
        "steps_per_s": steps / dt,
        "samples_per_s": steps * batch / dt,
        "step_ms": 1000 * dt / steps,
        "compile_s": round(compile_s, 1),
        "params": bc.count_params(model),
        "model_config": bcfg.as_dict(),
        "device_kind": jax.devices()[0].device_kind,
    }


def _add_privileged(obs: list[dict], rng) -> None:
    """Privileged keys for policies that declare needs_privileged (the stand-in VLA): LIBERO-Object
    task 0's geometry, the hand at its home pose, targets scattered on the floor."""
    import numpy as np

    from corrector.policy.privileged import privileged_obs
    from envs_mjx import scene, suites
    from envs_mjx.env import Env, Privileged

    env = Env(scene.build_scene(suites.load("libero_object", 0)), nworld=1)
    n, k = len(obs), len(env.scene.movable)
    obj = np.zeros((n, k, 3), np.float32)
    obj[:, :, :2] = rng.uniform(-0.25, 0.25, (n, k, 2))
    obj[:, :, 2] = 0.04
    priv = Privileged(
        obj_pos=obj,
        obj_quat=np.tile([1.0, 0, 0, 0], (n, k, 1)),
        obj_vel=np.zeros((n, k, 3)),
        fixture_pos=np.zeros((n, 0, 3)),
        fixture_yaw=np.zeros((n, 0)),
        goal_pos=np.tile([0.1, 0.25, 0.07], (n, 1)),
        eef_pos=np.tile([-0.15, 0.0, 0.25], (n, 1)),
        eef_mat=np.tile(np.diag([1.0, -1.0, -1.0]), (n, 1, 1)),
        eef_vel=np.zeros((n, 3)),
        fingers=np.tile([0.04, -0.04], (n, 1)),
        touching=np.zeros((n, k + 2, k + 2), bool),
    )
    for i, (o, p) in enumerate(zip(obs, privileged_obs(env, priv))):
        o.update(p)
        o["privileged/episode"], o["privileged/t"] = np.int64(i), np.int32(0)


def bench_verifier(model: str, checkpoint: str | None, batch: int, calls: int) -> dict:
    from corrector import checkpoint as ckpt
    from corrector import learned, verifiers

    m = ckpt.load(checkpoint)[0] if checkpoint else verifiers.make(model)
    feats = learned.step_latency(m, batch=batch, calls=calls)
    images = learned.step_latency(m, batch=batch, calls=calls, from_images=True)
    return {
        "bench": "verifier",
        "model": checkpoint or model,
        "batch": batch,
        "calls": calls,
        "step_p50_ms": feats["p50_ms"],
        "step_p95_ms": feats["p95_ms"],
        "with_features_p50_ms": images["p50_ms"],
        "with_features_p95_ms": images["p95_ms"],
        "device": str(jax.devices()[0]),
        "device_kind": jax.devices()[0].device_kind,
    }


def _counts(text: str, flag: str) -> list[int]:
    """ "1024,4096" -> [1024, 4096]; ValueError saying what to pass."""
    try:
        counts = [int(x) for x in text.split(",")]
    except ValueError:
        counts = []
    if not counts or min(counts) < 1:
        raise ValueError(f"{flag} {text!r}: expected comma-separated positive integers such as 1024,4096")
    return counts


def _env_args(parser, steps: int):
    """The flags both env benchmarks take."""
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--worlds", default="4096", help="comma-separated batch sizes")
    parser.add_argument("--steps", type=int, default=steps)
    parser.add_argument("--render", default="none", choices=["none", "policy", "schedule"])
    return parser


@cli.command
def main(argv=None):
    from envs_mjx.replay import BOX_BOX  # the box-box contact choices

    ap = cli.parser(__doc__)
    sub = ap.add_subparsers(dest="what", required=True)
    e = _env_args(sub.add_parser("env", help="env steps per second"), steps=200)
    e.add_argument(
        "--devices", default=None, help="comma-separated local device counts (weak scaling: --worlds per device)"
    )
    lb = _env_args(
        sub.add_parser("libero", help="env steps per second on LIBERO's own scenes (envs_mjx.libero_scene)"), steps=50
    )
    lb.add_argument("--iterations", type=int, default=None, help="solver iterations (LIBERO: 100)")
    lb.add_argument("--ls-iterations", type=int, default=None, help="line-search iterations (LIBERO: 50)")
    lb.add_argument("--cone", default=None, choices=["elliptic", "pyramidal"], help="friction cone (LIBERO: elliptic)")
    lb.add_argument("--profile", action="store_true", help="also time forward / step / controller separately")
    lb.add_argument(
        "--box-box",
        default="primitive",
        choices=BOX_BOX,
        help="MJX-Warp's box-box contacts: C MuJoCo's analytic ones (LIBERO's) or its GJK (envs_mjx.replay.warp_model)",
    )
    lb.add_argument(
        "--arm-dynamics", default="tree", choices=["tree", "forward"], help="the controller's view of the arm (osc)"
    )
    lb.add_argument(
        "--policy-samples", type=int, default=None, help="samples per pixel and axis, policy views (LIBERO's: 2)"
    )
    c = sub.add_parser("controller", help="commanded vs achieved eef displacement over random actions")
    c.add_argument("--suite", default="libero_object")
    c.add_argument("--task", type=int, default=0)
    c.add_argument("--worlds", type=int, default=16)
    c.add_argument("--steps", type=int, default=40)
    p = sub.add_parser("policy", help="frozen-policy infer_batch throughput, in-process or over websocket")
    p.add_argument("--policy", default="noop", help="embedded policy spec: noop, scripted, bc:RUN_OR_CHECKPOINT")
    p.add_argument("--transport", default="inprocess", choices=["inprocess", "websocket"])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--connections", type=int, default=8, help="websocket connections in flight")
    t = sub.add_parser("bctrain", help="training steps per second of the learned policy (train.policy's step)")
    t.add_argument("--batch", type=int, default=128)
    t.add_argument("--image-size", type=int, default=112, help="stored view size: 224, or 112 (train.demos' default)")
    t.add_argument("--steps", type=int, default=50, help="timed steps")
    t.add_argument("--warmup", type=int, default=5, help="untimed steps first (the first compiles)")
    t.add_argument("--model-config", default="{}", help="JSON of BCConfig fields to change")
    v = sub.add_parser("verifier", help="latency of one online Learned Verifier step")
    v.add_argument("--model", default="gru", help="registered verifier variant (fresh weights)")
    v.add_argument("--checkpoint", default=None, help="a train.verifier checkpoint or run folder instead")
    cli.add_allow_module(v)
    v.add_argument("--batch", type=int, default=1, help="environments per step (4096 for the GPU figure)")
    v.add_argument("--calls", type=int, default=1000)
    args = ap.parse_args(argv)
    cli.import_allowed(getattr(args, "allow_module", []))
    if args.what == "verifier":
        if args.batch < 1 or args.calls < 1:
            ap.error("--batch and --calls must be >= 1")
        with cli.bad_input():
            r = bench_verifier(args.model, args.checkpoint, args.batch, args.calls)
        print(
            f"verifier {r['model']}, batch {r['batch']}: step p50 {r['step_p50_ms']:.3f} ms, p95 {r['step_p95_ms']:.3f} ms; "
            f"with featurizer p50 {r['with_features_p50_ms']:.3f} ms, p95 {r['with_features_p95_ms']:.3f} ms "
            f"({r['calls']} calls on {r['device_kind']})"
        )
        cli.emit(r)
        return 0
    if args.what == "bctrain":
        if args.batch < 1 or args.steps < 1 or args.warmup < 1:
            ap.error("--batch, --steps and --warmup must be >= 1")
        with cli.bad_input():
            r = bench_bc_train(args.batch, args.image_size, args.steps, args.warmup, args.model_config)
        print(
            f"bc training, batch {r['batch']} at {r['image_size']} px: {r['steps_per_s']:.1f} steps/s "
            f"({r['samples_per_s']:,.0f} samples/s, {r['step_ms']:.1f} ms/step; compile {r['compile_s']} s; "
            f"{r['params']:,} parameters) on {r['device_kind']}"
        )
        cli.emit(r)
        return 0
    if args.what == "policy":
        r = bench_policy(args.policy, args.transport, args.batch, args.iters, args.connections)
        c = r["connections"]
        via = f"over websocket ({c} connection{'s' * (c != 1)})" if r["transport"] == "websocket" else "in-process"
        print(
            f"{r['policy']} {via}, batch {r['batch']}: {r['requests_per_s']:,.0f} requests/s, batch latency "
            f"p50 {r['batch_p50_ms']:.1f} ms, p95 {r['batch_p95_ms']:.1f} ms, {r['failed_rows']} failed rows "
            f"({r['cpus']} CPUs)"
        )
        cli.emit(r)
        return 0
    if args.what == "libero":
        with cli.bad_input():
            worlds = _counts(args.worlds, "--worlds")
            if args.policy_samples is not None and args.policy_samples < 1:
                raise ValueError(f"--policy-samples must be 1 or more (LIBERO's: 2), got {args.policy_samples}")
        settings = {"iterations": args.iterations, "ls_iterations": args.ls_iterations, "cone": args.cone}
        for n in worlds:
            r = bench_libero(
                args.suite,
                args.task,
                n,
                args.steps,
                args.render,
                settings,
                args.profile,
                args.arm_dynamics,
                args.policy_samples,
                args.box_box,
            )
            print(
                f"{r['scene']} ({r['settings']}, arm {r['arm_dynamics']}), {n} worlds, render {r['render']}: {r['env_steps_per_s']:,.0f} env steps/s "
                f"({r['contacts_per_world_now']:.0f} contacts/world; compile {r['step_compile_s']:.0f} s) on {r['device_kind']}",
                flush=True,
            )
            cli.emit(r)
        return 0
    if args.what == "controller":
        r = bench_controller(args.suite, args.task, args.worlds, args.steps)
        print(
            f"position error per step: mean {r['pos_err_mean_m'] * 100:.2f} cm, p95 {r['pos_err_p95_m'] * 100:.2f} cm "
            f"(commanded mean {r['commanded_mean_m'] * 100:.2f} cm); rotation error mean {r['rot_err_mean_rad']:.3f} rad, "
            f"p95 {r['rot_err_p95_rad']:.3f} rad on {r['device_kind']}"
        )
        cli.emit(r)
        return 0
    rows = []
    from envs_mjx.env import pick_devices

    with cli.bad_input():
        pools = [None] if args.devices is None else [pick_devices(c) for c in args.devices.split(",")]
        worlds = _counts(args.worlds, "--worlds")
    for devs in pools:
        c = len(devs) if devs else None
        for w in worlds:
            total = w * (c or 1)
            r = bench_env(args.suite, args.task, total, args.steps, args.render, devs)
            base = next((b for b in rows if b["worlds"] // b["devices"] == w), None) if c else None
            if base is not None:
                r["scaling_efficiency"] = r["env_steps_per_s"] / (
                    r["devices"] / base["devices"] * base["env_steps_per_s"]
                )
            eff = f", scaling efficiency {r['scaling_efficiency']:.1%}" if "scaling_efficiency" in r else ""
            print(
                f"worlds={total} devices={r['devices']} render={args.render}: {r['env_steps_per_s']:,.0f} env steps/s"
                f"{eff} (step compile {r['step_compile_s']:.1f}s, reset+compile {r['reset_and_compile_s']:.1f}s) "
                f"on {r['device_kind']}",
                flush=True,
            )
            rows.append(r)
    cli.emit(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
