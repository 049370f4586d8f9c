"""Batched env over LIBERO's own scenes, stepped as LIBERO's ``env.step`` and reset as openpi's eval.

    env = LiberoEnv("libero_spatial", 0, nworld=64)
    state = env.reset(episodes)               # (N,) int: LIBERO's initial state e mod 50 + 10 waits
    state = env.step(state, actions)          # (N, 7) OSC_POSE actions in [-1, 1], one 20 Hz step
    obs = env.observe(state)                  # {"state": (N, 8)}: openpi's observation/state
    obs = env.observe(state, images="policy")     # + {"agentview", "wrist"}: (N, 224, 224, 3) uint8
    obs = env.observe(state, images="verifier")   # + {"agentview", "wrist"}: (N, 112, 112, 3) upright
    env.success(state)                        # (N,) bool: LIBERO's goal test (libero_predicates)
    env.libero_observations(state)            # {robot0_eef_pos: (N, 3), ...}: LIBERO's obs dict
    env.prompt, env.max_steps                 # LIBERO's task.language; openpi's step cap

The scene is LIBERO's (``libero_scene.build``), the controller robosuite's OSC_POSE
(``envs_mjx.osc``) on MJX-Warp, the observations LIBERO's (``envs_mjx.libero_obs``). Every method
is a pure jitted function of the pytree :class:`LiberoState`; ``step`` and ``reset`` check their
arguments' shapes on the host first (ValueError saying what to pass), which works under an outer
``jit`` too (shapes are static).

One ``step`` is LIBERO's ``env.step``, with the substeps of ``envs_mjx.replay.Replay``: the goal
and 24 substeps (``osc.step``), then the 25th (``osc.control`` + ``mjx.step``). LIBERO samples its
observations right after the 24th ``mj_step`` (poses: the kinematics of qpos after 23
integrations, qpos after 24), so :class:`LiberoState` keeps what was seen there (LIBERO's
observation dict and the camera / geom / light frames the renderer reads, not a second full
``mjx.Data``), and ``observe`` returns those; ``success`` reads the data at the end of the step, as
LIBERO's ``check_success`` does.

``reset(episodes)`` does what openpi's ``examples/libero/main.py`` does for episode e: LIBERO's
initial state ``e mod 50`` (``libero_data.init_states``) set as ``env.set_init_state`` leaves it
(``mjx.forward``, ``osc.libero_reset``: robosuite's controller still holding its view of the arm
from ``env.reset``), then ``num_steps_wait = 10`` steps of ``[0, 0, 0, 0, 0, 0, -1]``. The policy's
first observation is the one the 10th wait step returns; ``t`` counts from 0 after the waits.

Fixture poses per world. LIBERO's fixtures (cabinet, stove, rack ...) are static bodies whose pose
each ``env.reset()`` redraws, and ``set_init_state`` does not overwrite, so episode e of openpi's
eval (``env.seed(7)``, then e + 1 resets) has its own poses (``libero_place.reset_draws``; what
``libero_scene.build(suite, task, episode=e)`` bakes into a model). MJX-Warp indexes a model
field that has a leading batch axis by ``worldid % batch`` (``mujoco_warp``: "*" fields such as
``body_pos``, ``body_quat``), so one compiled model serves all episodes: every function that calls
MJX-Warp replaces the model's ``body_pos`` / ``body_quat`` with the rows of each world's episode
(``(N, nbody, 3)``, ``(N, nbody, 4)``, gathered from a (50, nbody, .) table of the 50 episodes,
float32) before it steps. Worlds of different episodes thus step with exactly the fixture poses of
``libero_scene.build(..., episode=e)``. Episode e >= 50 is episode e mod 50 in every respect
(initial state and fixtures), so ``state.episode`` may run past 50 but the world repeats an
earlier one. The host-side model (``env.scene.model``: the renderer's static data, the goal
tables) is episode 0's; the renderer and the goal test read poses only from the data.

Several devices (``devices=[...]``): as ``envs_mjx.env.Env``, the worlds split evenly over a one-axis
mesh ("worlds"); reset, step and success run under ``jax.shard_map``, each device with its own
contact buffers (NACONMAX per world) and its own worlds' fixture rows. Rendering on several devices
is not implemented (``libero_obs.Renderer`` holds one device's render context): ``observe`` with
images raises ValueError there.

``init_states="sampled"``: episode e is instead a seeded placement, what the original's
``env.reset()`` draws after ``env.seed(cfg.sampled_seed + e)`` (fixtures, objects, articulations:
``libero_place.reset_draws``), the robot as LIBERO's initial state 0 holds it, objects at rest where
the samplers put them (the waits let them settle): more variety than the benchmark's 50 states,
for training data.

``init_states="mixed"``: both tables, one after the other: episodes 0..49 are LIBERO's initial
states as ``"libero"`` gives them (fixture poses included), episode 50 + j is seeded placement j as
``"sampled"`` gives it, so ``env.episodes`` is 50 + ``cfg.sampled_episodes``. In every mode episode
e runs row ``e mod env.episodes`` of its table.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from mujoco import mjx

from envs_mjx import images as images_mod
from envs_mjx import (
    libero_data,
    libero_expert,
    libero_obs,
    libero_place,
    libero_predicates,
    libero_scene,
    osc,
    perturb,
    reference,
    rotations,
    suites,
)
from envs_mjx.replay import BOX_BOX, NACONMAX, NJMAX, check_assets, warp_model

__all__ = [
    "LiberoConfig",
    "LiberoEnv",
    "LiberoState",
    "SkillTables",
    "View",
    "fixture_tables",
    "place_static_geoms",
    "skill_privileged",
    "skill_tables",
    "table_size",
]

#: openpi's LIBERO_DUMMY_ACTION: no motion, gripper open.
WAIT_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
#: LIBERO's initial states per task (``.pruned_init``); episodes wrap modulo this.
EPISODES = 50
#: What ``init_states`` takes.
INIT_MODES = suites.INIT_STATES


@dataclasses.dataclass(frozen=True)
class LiberoConfig:
    """openpi's LIBERO evaluation (``examples/libero/main.py``) and the port's buffer sizes."""

    wait_steps: int = 10  # num_steps_wait: no-op steps after set_init_state, before the policy
    wait_action: tuple[float, ...] = WAIT_ACTION
    seed: int = libero_place.OPENPI_SEED  # env.seed(7): which fixture poses each episode gets
    sampled_episodes: int = 1000  # init_states "sampled" / "mixed": seeded placements drawn
    sampled_seed: int = 0  # placement j is the reset after env.seed(sampled_seed + j)
    naconmax: int = NACONMAX  # contacts per world (MJX-Warp's buffer is NACONMAX x worlds)
    njmax: int = NJMAX  # constraint rows per world
    box_box: str = BOX_BOX[0]  # MJX-Warp's box-box contacts: C MuJoCo's ("primitive") or GJK ("convex")
    osc: osc.OSCConfig = osc.OSCConfig()
    obs: libero_obs.ObsConfig = libero_obs.ObsConfig()


def table_size(init_states: str, cfg: LiberoConfig = LiberoConfig()) -> int:
    """Rows of the initial-state table of ``LiberoEnv(..., init_states=init_states, cfg=cfg)``
    (its ``episodes``): 50, ``cfg.sampled_episodes``, or both for "mixed"."""
    if init_states not in INIT_MODES:
        raise ValueError(f"init_states={init_states!r}; expected one of {', '.join(INIT_MODES)}")
    return {"libero": EPISODES, "sampled": cfg.sampled_episodes, "mixed": EPISODES + cfg.sampled_episodes}[init_states]


def place_static_geoms(m: mujoco.MjModel, d: mjx.Data) -> mjx.Data:
    """Each world's static geoms placed on its own bodies: d (N, ...) after a forward -> d.

    MJX-Warp treats geoms welded to the world (fixtures, table, walls; not under a mocap body) as
    static: it computes their `geom_xpos` / `geom_xmat` once, in `make_data`, from the model it is
    given, and kinematics never touches them again. With each world's fixture poses in a batched
    `body_pos` / `body_quat` (`LiberoEnv._model`), a world's fixtures would keep the compiled
    model's poses (openpi's first episode) for contacts and renders while its bodies, and LIBERO's
    initial state placed against them, are elsewhere. Their poses are recomputed here from the
    worlds' body frames (`xpos`, `xmat`, which forward computes for every body) and then persist."""
    body = m.geom_bodyid
    static = np.flatnonzero((m.body_weldid[body] == 0) & (m.body_mocapid[m.body_rootid[body]] == -1))
    if not len(static):
        return d
    b = body[static]
    xmat = d.xmat[:, b]  # (N, G, 3, 3)
    pos = d.xpos[:, b] + jnp.einsum("ngij,gj->ngi", xmat, jnp.asarray(m.geom_pos[static], d.xpos.dtype))
    rot = xmat @ rotations.quat_to_mat(jnp.asarray(m.geom_quat[static], d.xpos.dtype))
    return d.replace(geom_xpos=d.geom_xpos.at[:, static].set(pos), geom_xmat=d.geom_xmat.at[:, static].set(rot))


@struct.dataclass
class View:
    """The poses LIBERO's renderer reads, as sampled at substep 24 (shapes for N worlds)."""

    geom_xpos: jax.Array  # (N, ngeom, 3) [m]
    geom_xmat: jax.Array  # (N, ngeom, 3, 3)
    cam_xpos: jax.Array  # (N, ncam, 3) [m]
    cam_xmat: jax.Array  # (N, ncam, 3, 3)
    light_xpos: jax.Array  # (N, nlight, 3) [m]
    light_xdir: jax.Array  # (N, nlight, 3)

    @staticmethod
    def of(d: mjx.Data) -> View:
        impl = d._impl
        return View(d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat, impl.light_xpos, impl.light_xdir)

    def onto(self, d: mjx.Data) -> mjx.Data:
        """``d`` with these poses: what the renderer reads of it."""
        return d.tree_replace({
            "geom_xpos": self.geom_xpos,
            "geom_xmat": self.geom_xmat,
            "cam_xpos": self.cam_xpos,
            "cam_xmat": self.cam_xmat,
            "_impl.light_xpos": self.light_xpos,
            "_impl.light_xdir": self.light_xdir,
        })  # fmt: skip


@struct.dataclass
class LiberoState:
    """A batch of N worlds between two LIBERO steps."""

    data: mjx.Data  # MJX-Warp data at the end of the last step (what success reads)
    ctl: osc.OSCState  # robosuite's controller state, (N, ...) leaves
    obs: dict  # LIBERO's observations as the last env.step returned them (libero_obs.observe names)
    view: View  # the render poses of the same moment
    t: jax.Array  # (N,) int32 control steps since the end of reset's waits
    episode: jax.Array  # (N,) int32 openpi episode index (initial state and fixtures: episode mod 50)


def fixture_tables(scene: libero_scene.LiberoScene, episodes: int = EPISODES, seed: int = libero_place.OPENPI_SEED):
    """(body_pos (E, nbody, 3), body_quat (E, nbody, 4)) float64 of openpi's episodes 0..E-1: row
    e is ``libero_scene.build(suite, task, episode=e).model``'s. ``scene`` is built with
    ``episode=None`` (fixtures at their compiled poses)."""
    m = scene.model
    draws = libero_place.reset_draws(scene, seed=seed, resets=episodes, model=m)
    body_pos = np.repeat(m.body_pos[None], episodes, axis=0)
    body_quat = np.repeat(m.body_quat[None], episodes, axis=0)
    # What libero_place.place writes, row by row (not 50 model copies: a scene's textures make
    # each copy ~200 MB).
    for e, draw in enumerate(draws):
        for name, (pos, quat) in draw.fixtures.items():
            bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{name}_main")
            if bid < 0:
                raise ValueError(f"fixture {name!r}: the model has no body {name}_main")
            body_pos[e, bid], body_quat[e, bid] = pos, quat
    return body_pos, body_quat


def sampled_tables(scene: libero_scene.LiberoScene, episodes: int, robot_state: np.ndarray, seed: int = 0):
    """(init_states (E, 1 + nq + nv), body_pos (E, nbody, 3), body_quat (E, nbody, 4)) float64 of
    ``episodes`` seeded placements: episode e is what the original's ``env.reset()`` draws after
    ``env.seed(seed + e)`` (``libero_place.reset_draws``: fixtures, objects as LIBERO's region and
    site samplers place them, articulations), the robot as ``robot_state`` (a LIBERO initial
    state) holds it, at rest. ``scene`` is built with ``episode=None``."""
    if episodes < 1:
        raise ValueError(f"sampled episodes must be >= 1, got {episodes}")
    m = scene.model
    body_pos = np.repeat(m.body_pos[None], episodes, axis=0)
    body_quat = np.repeat(m.body_quat[None], episodes, axis=0)
    states = np.zeros((episodes, 1 + m.nq + m.nv))
    for e in range(episodes):
        draw = libero_place.reset_draws(scene, seed=seed + e, resets=1, model=m)[0]
        qpos = np.array(robot_state[1 : 1 + m.nq], np.float64)
        for name, (pos, quat) in draw.objects.items():
            adr = m.jnt_qposadr[m.joint(f"{name}_joint0").id]
            qpos[adr : adr + 3], qpos[adr + 3 : adr + 7] = pos, quat
        for joint, value in draw.joints.items():
            qpos[m.jnt_qposadr[m.joint(joint).id]] = value
        for name, (pos, quat) in draw.fixtures.items():
            bid = m.body(f"{name}_main").id
            body_pos[e, bid], body_quat[e, bid] = pos, quat
        states[e, 1 : 1 + m.nq] = qpos
    return states, body_pos, body_quat


class LiberoEnv:
    """One LIBERO task over ``nworld`` worlds (see the module docstring). Compiles on first use
    (CPU: about a minute for reset + step; each view's renderer ~10 s more).

    Args:
        suite: one of LIBERO's suites (``libero_data.SUITES``; the port builds floor and tabletop
            scenes: LIBERO-Object, -Spatial, -Goal).
        task: index in LIBERO's order, or the BDDL stem.
        nworld: worlds per batch (a multiple of the device count).
        devices: None (the default device) or the devices to split the worlds over.
        init_states: ``"libero"`` (LIBERO's 50 initial states), ``"sampled"`` (seeded placements
            as LIBERO's samplers draw them, ``sampled_tables``; ``cfg.sampled_episodes`` of them)
            or ``"mixed"`` (the 50, then the placements; ``table_size``).
        cfg: :class:`LiberoConfig`.

    Raises:
        ValueError: unknown suite or task, a scene the port does not build, a bad nworld /
            devices split, an init mode not in ``INIT_MODES``.
        FileNotFoundError: LIBERO's assets or robosuite's models are not cached (what to fetch).
    """

    def __init__(
        self, suite: str, task: int | str, nworld: int, devices=None, init_states: str = "libero", cfg=LiberoConfig()
    ):
        if init_states not in INIT_MODES:
            raise ValueError(f"init_states={init_states!r}; expected one of {', '.join(INIT_MODES)}")
        if suite not in libero_data.SUITES:
            raise ValueError(f"unknown suite {suite!r}; LIBERO's suites are {', '.join(libero_data.SUITES)}")
        index, stem = reference.resolve_task(suite, task)
        if int(nworld) < 1:
            raise ValueError(f"nworld must be >= 1, got {nworld}")
        devices = list(devices) if devices is not None else None
        if devices is not None and (not devices or nworld % len(devices)):
            raise ValueError(
                f"nworld {nworld} does not split evenly over {len(devices or [])} devices; pass a multiple "
                "of the device count"
            )
        check_assets(suite, index)
        self.suite, self.task, self.stem, self.nworld, self.cfg = suite, index, stem, int(nworld), cfg
        self.devices = devices if devices is not None and len(devices) > 1 else None
        self.local_nworld = self.nworld // len(self.devices) if self.devices else self.nworld
        self.mesh = Mesh(np.array(self.devices), ("worlds",)) if self.devices else None

        compiled = libero_scene.build(suite, index, episode=None)
        libero_states = libero_data.init_states(suite, stem)  # (50, 1 + nq + nv) float64
        if libero_states.shape[0] != EPISODES:
            raise ValueError(f"{suite} task {stem}: {libero_states.shape[0]} initial states; expected {EPISODES}")
        parts = []  # (init_states, body_pos, body_quat) of each part of the table, in episode order
        if init_states in ("libero", "mixed"):
            parts.append((libero_states, *fixture_tables(compiled, seed=cfg.seed)))
        if init_states in ("sampled", "mixed"):
            parts.append(sampled_tables(compiled, cfg.sampled_episodes, libero_states[0], cfg.sampled_seed))
        self._init_states, body_pos, body_quat = (np.concatenate(rows) for rows in zip(*parts))
        self.init_mode, self.episodes = init_states, len(self._init_states)
        m = compiled.model  # a fresh model of this build: placed in place as episode 0's (libero_place.place)
        m.body_pos[:], m.body_quat[:] = body_pos[0], body_quat[0]
        self.scene = compiled
        self.prompt = self.scene.language
        self.max_steps = suites.openpi_step_cap(suite)
        self._body_pos = body_pos.astype(np.float32)
        self._body_quat = body_quat.astype(np.float32)
        self.consts = osc.model_consts(m, cfg.osc)
        self.tables = libero_obs.tables(m, self.scene.objects, cfg.obs)
        self.goal = libero_predicates.build(m, self.scene.spec)
        # Overflow warnings are per-step host callbacks that stall the GPU (envs_mjx.env.Env).
        self.mx = warp_model(m, cfg.box_box).tree_replace({"opt._impl.warn_overflow": 0})
        self._renderers: dict[int, libero_obs.Renderer] = {}
        self._reset = self._per_device(self._reset_fn)
        self._step = self._per_device(self._step_fn)
        self.success = self._per_device(self._success_fn)
        self._privileged = self._per_device(self._privileged_of)  # traced when first called
        self._set_data = self._per_device(self._set_data_of)
        self._state_obs = jax.jit(lambda s: {"state": libero_obs.openpi_state(s.obs)})
        self._to_policy = jax.jit(lambda raw: images_mod.openpi_image(libero_obs.upright(raw)))
        self._render_data = jax.jit(lambda s: s.view.onto(s.data))

    def _per_device(self, fn):
        """jit(fn) on one device; with several, jit(shard_map(fn)), every argument and output split
        along axis 0 (``envs_mjx.env.Env._per_device``)."""
        if self.mesh is None:
            return jax.jit(fn)
        spec = PartitionSpec("worlds")

        def call(*args):
            return jax.shard_map(fn, mesh=self.mesh, in_specs=(spec,) * len(args), out_specs=spec, check_vma=False)(
                *args
            )

        return jax.jit(call)

    @property
    def sharding(self):
        """The world-axis sharding of batch arrays (None on one device)."""
        return NamedSharding(self.mesh, PartitionSpec("worlds")) if self.mesh is not None else None

    # --- pure functions over one device's worlds ----------------------------------------------
    def _model(self, episode: jax.Array):
        """The model with each world's fixture poses (episode mod ``self.episodes``): batched
        body_pos / body_quat."""
        e = episode % self.episodes
        return self.mx.tree_replace({
            "body_pos": jnp.asarray(self._body_pos)[e],
            "body_quat": jnp.asarray(self._body_quat)[e],
        })  # fmt: skip

    def _reset_fn(self, episodes: jax.Array) -> LiberoState:
        m, n, cfg = self.scene.model, episodes.shape[0], self.cfg
        mx = self._model(episodes)
        d = jax.vmap(lambda _: mjx.make_data(m, impl="warp", naconmax=cfg.naconmax * n, njmax=cfg.njmax))(jnp.arange(n))
        s = jnp.asarray(self._init_states)[episodes % self.episodes].astype(d.qpos.dtype)
        d = d.replace(time=s[:, 0], qpos=s[:, 1 : 1 + m.nq], qvel=s[:, 1 + m.nq : 1 + m.nq + m.nv])
        d = jax.vmap(lambda d: mjx.forward(mx, d))(d)  # each world's body poses, its fixtures' included
        d = place_static_geoms(m, d)
        d = jax.vmap(lambda d: mjx.forward(mx, d))(d)  # set_init_state's sim.forward(), with them in place
        ctl = jax.vmap(lambda d: osc.libero_reset(cfg.osc, self.consts, mx, d))(d)
        state = LiberoState(
            data=d,
            ctl=ctl,
            obs=libero_obs.observe(self.tables, d),
            view=View.of(d),
            t=jnp.zeros(n, jnp.int32),
            episode=episodes.astype(jnp.int32),
        )
        wait = jnp.tile(jnp.asarray(cfg.wait_action, d.qpos.dtype), (n, 1))
        state = jax.lax.fori_loop(0, cfg.wait_steps, lambda _, s: self._step_fn(s, wait), state)
        return state.replace(t=jnp.zeros(n, jnp.int32))

    def _step_fn(self, state: LiberoState, actions: jax.Array) -> LiberoState:
        cfg, consts = self.cfg.osc, self.consts
        mx = self._model(state.episode)
        one = lambda d, ctl, action: osc.libero_step(mx, d, ctl, action, cfg, consts)
        d, ctl, d_obs = jax.vmap(one)(state.data, state.ctl, actions.astype(state.data.qpos.dtype))
        return state.replace(
            data=d, ctl=ctl, obs=libero_obs.observe(self.tables, d_obs), view=View.of(d_obs), t=state.t + 1
        )

    def _success_fn(self, state: LiberoState) -> jax.Array:
        return self.goal.success(state.data)

    # --- host API -------------------------------------------------------------------------------
    def reset(self, episodes) -> LiberoState:
        """episodes (N,) int >= 0 -> the state after openpi's wait steps (module docstring)."""
        shape = tuple(np.shape(episodes))
        if shape != (self.nworld,):
            raise ValueError(f"episodes have shape {shape}; expected ({self.nworld},): one episode index per world")
        if not _is_traced(episodes):
            e = np.asarray(episodes)
            if not np.issubdtype(e.dtype, np.integer):
                raise ValueError(f"episodes have dtype {e.dtype}; expected integers (openpi's episode index)")
            if (e < 0).any():
                raise ValueError(f"episodes must be >= 0; got {e[e < 0][:5].tolist()}")
        return self._reset(jnp.asarray(episodes, jnp.int32))

    def step(self, state: LiberoState, actions) -> LiberoState:
        """One LIBERO env.step of every world; actions (N, 7): dx dy dz [x 0.05 m], droll dpitch dyaw
        [x 0.5 rad], gripper (-1 open, +1 close), clipped to [-1, 1] by the controller."""
        shape = tuple(np.shape(actions))
        if shape != (self.nworld, 7):
            raise ValueError(
                f"actions have shape {shape}; expected ({self.nworld}, 7): one LIBERO OSC_POSE action per world "
                "(dx dy dz, droll dpitch dyaw, gripper)"
            )
        if not _is_traced(actions) and not np.isfinite(np.asarray(actions)).all():
            bad = np.flatnonzero(~np.isfinite(np.asarray(actions)).all(axis=1))
            raise ValueError(f"actions for worlds {bad[:10].tolist()} contain NaN or inf; refusing to step")
        return self._step(state, jnp.asarray(actions, jnp.float32))

    def observe(self, state: LiberoState, images: str | None = None) -> dict:
        """{"state": (N, 8)}: openpi's observation/state (robot0_eef_pos, axis-angle of
        robot0_eef_quat without sign flip, robot0_gripper_qpos) of what the last step observed;
        with images="policy" also {"agentview", "wrist"} (N, 224, 224, 3) uint8 as openpi sends them
        (LIBERO's 256 px frame, ``img[::-1, ::-1]``, resize_with_pad to 224); images="verifier":
        (N, 112, 112, 3) uint8 upright views (rendered at 112 px)."""
        obs = self._state_obs(state)
        if images is None:
            return obs
        if images not in ("policy", "verifier"):
            raise ValueError(f"images={images!r}; expected None, 'policy' or 'verifier'")
        if self.mesh is not None:
            raise ValueError(
                "rendering LIBERO's views on several devices is not implemented (libero_obs.Renderer holds one "
                "device's render context); make the env with devices=None to render"
            )
        res = images_mod.POLICY_RENDER if images == "policy" else images_mod.VERIFIER_RES
        raw = self.render(state, res)
        if images == "policy":
            views = {k: self._to_policy(v) for k, v in raw.items()}
        else:
            views = {k: libero_obs.upright(v) for k, v in raw.items()}
        obs["agentview"], obs["wrist"] = views["agentview"], views["robot0_eye_in_hand"]
        return obs

    def render(self, state: LiberoState, res: int = images_mod.POLICY_RENDER) -> dict:
        """{camera: (N, res, res, 3) uint8} of what the last step observed, in LIBERO's raw
        orientation (bottom row first, as robosuite returns them; ``libero_obs.upright`` flips)."""
        if res not in self._renderers:
            obs_cfg = dataclasses.replace(self.cfg.obs, resolution=int(res))
            self._renderers[res] = libero_obs.Renderer(self.scene.model, self.local_nworld, obs_cfg)
        return self._renderers[res](self.mx, self._render_data(state))

    def libero_observations(self, state: LiberoState) -> dict:
        """LIBERO's observation dict of the last step (``libero_obs.observe`` names, (N, k) each)."""
        return state.obs

    def truncated(self, state: LiberoState) -> jax.Array:
        """(N,) bool: the world has run openpi's step cap for the suite (``max_steps``)."""
        return state.t >= self.max_steps

    # --- what the closed loop reads (corrector.loop, envs_mjx.perturb, corrector.teacher) -------
    def start(self, keys: jax.Array, episodes) -> LiberoState:
        """The worlds' first states for episodes (N,) (``reset``); the reset keys (N, 2) seed only
        the perturbations, so a world's initial state is a function of its episode index alone."""
        return self.reset(episodes)

    @functools.cached_property
    def expert_view(self):
        """(``libero_expert.Tables``, ``libero_expert.Task``) of this scene, read from initial
        state 0: the privileged view the rule teacher, the perturbations and the scripted policies
        share. A pick-and-place, an articulation (``Task.skill``: open a drawer, turn the stove's
        knob) or both (``Task.chained``); UnsupportedGoal for goals the expert does not solve."""
        t = libero_expert.tables(self.scene, self._init_states[0])
        return t, libero_expert.task_consts(self.scene, t, self._init_states[0])

    @functools.cached_property
    def skill_view(self) -> SkillTables | None:
        """:class:`SkillTables` of an articulation goal (``expert_view``'s ``Task.skill``); None else."""
        t, task = self.expert_view
        return None if task.skill is None else skill_tables(self.scene, t, task)

    def privileged(self, state: LiberoState):
        """``envs_mjx.env.Privileged`` of every world (``libero_expert.privileged``): object box
        centres, fixtures, the grip site, fingers, contacts, the goal's position, for rim grasps
        where the rim is pinched and, for an articulation goal, its handle, the joint's progress
        and which fingers touch the moving part (:func:`skill_privileged`)."""
        return self._privileged(state)

    def _privileged_of(self, state: LiberoState):
        t, task = self.expert_view
        d = state.data
        contacts = libero_expert.mjx_contacts(d)
        priv = libero_expert.privileged(t, d, contacts)
        if task.skill is None or task.chained:  # a pure articulation has no goal position (the expert's zeros)
            priv = libero_expert.goal_position(task, d, priv, t)
        if task.skill is not None:
            priv = skill_privileged(self.skill_view, d, contacts, priv)
        return priv

    def task_consts(self):
        """The scripted expert's constants of this task (``envs_mjx.expert.TaskConsts``): what the
        scripted pick-and-place policies read. UnsupportedGoal for an articulation goal, which they
        do not solve."""
        task = self.expert_view[1]
        _refuse_skill(self.stem, task, "the scripted pick-and-place policies")
        return task.consts

    def set_data(self, state: LiberoState, d: mjx.Data) -> LiberoState:
        """``state`` with data ``d`` edited in place (objects moved): positions, contacts and what
        the step observed recomputed from it, with each world's fixture poses."""
        return self._set_data(state, d)

    def _set_data_of(self, state: LiberoState, d: mjx.Data) -> LiberoState:
        mx = self._model(state.episode)
        d = jax.vmap(lambda d: mjx.forward(mx, d))(d)
        return state.replace(data=d, obs=libero_obs.observe(self.tables, d), view=View.of(d))

    def shift_geometry(self, cfg):
        """What ``envs_mjx.perturb`` needs to move this task's target and goal. LIBERO's fixtures
        are static bodies, so a goal on a fixture (stove, cabinet) cannot be shifted.
        UnsupportedGoal for an articulation goal (no target object to shift, a drawer to open)."""
        t, task = self.expert_view
        _refuse_skill(self.stem, task, "the perturbations")
        sc, m = self.scene, self.scene.model
        owner = sc.goal_owner
        d = mujoco.MjData(m)
        d.qpos[:] = self._init_states[0][1 : 1 + m.nq]
        mujoco.mj_forward(m, d)
        radius = [float(np.linalg.norm(h[:2])) for h in t.box_half]
        radius += [_footprint_radius(m, d, b) for b in t.fixture_bodies]
        return perturb.ShiftGeometry(
            task=self.stem,
            goal=sc.goal,
            target=sc.objects.index(sc.target),
            goal_obj=sc.objects.index(owner) if owner in sc.objects else -1,
            goal_fix=-1,
            radius=np.asarray(radius),
            half_z=np.asarray(t.box_half[:, 2]),
            surface_z=libero_place.surface_z(sc),
            bounds=libero_place.workspace(sc, cfg.floor_margin, cfg.table_margin),
            obj_qpos=np.asarray([m.jnt_qposadr[m.body_jntadr[b]] for b in t.object_bodies], np.int64),
            obj_dof=np.asarray(t.object_dof, np.int64),
            fix_mocap=np.full(len(sc.fixtures), -1, np.int64),
        )


class SkillTables(NamedTuple):
    """What :func:`skill_privileged` reads of an articulation goal (NumPy; static: close over it
    in jit): the handle, the driven joint and LIBERO's test of it, the moving part's geoms."""

    handle: int  # the handle geom (``Skill.geom``): a drawer's bar, a knob's lever
    qpos: int  # the driven joint's qpos address
    sign: float  # +1: LIBERO's test is q > threshold (or >=), -1: q < threshold
    threshold: float  # LIBERO's threshold [m or rad]
    part: np.ndarray  # (ngeom,) bool: geoms of the moving part (the subtree of the handle's body)
    finger: np.ndarray  # (ngeom,) int32: 0 for the left finger's geoms, 1 the right's, -1 others


def skill_tables(scene: libero_scene.LiberoScene, t: libero_expert.Tables, task: libero_expert.Task) -> SkillTables:
    """:class:`SkillTables` of ``task.skill``. The threshold is LIBERO's: the goal's own test for an
    Open / TurnOn goal, the drawer's Open test of its fixture's category before a place into it
    (``Task.chained``), as ``libero_expert`` drives them."""
    m, sk = scene.model, task.skill
    if task.chained:
        j = int(np.flatnonzero(m.jnt_qposadr == sk.qpos)[0])
        root = int(m.body_rootid[m.jnt_bodyid[j]])
        category = scene.spec.fixtures.get(m.body(root).name.removesuffix("_main"), "")
        op, threshold = libero_predicates.ARTICULATION[category]["open"]
    else:
        (term,) = libero_predicates.build(m, scene.spec).terms
        op, threshold = term.op, term.threshold
    n_tracked = len(t.objects) + len(t.fixtures)  # the fingers' rows of ``Tables.geom_track``
    finger = np.where(t.geom_track >= n_tracked, t.geom_track - n_tracked, -1).astype(np.int32)
    body = m.geom_bodyid[sk.geom]
    inside = np.zeros(m.nbody, bool)
    inside[body] = True
    for b in range(body + 1, m.nbody):  # parents come first in MuJoCo's body order
        inside[b] = inside[m.body_parentid[b]]
    return SkillTables(
        handle=int(sk.geom),
        qpos=int(sk.qpos),
        sign=1.0 if op.startswith(">") else -1.0,
        threshold=float(threshold),
        part=inside[m.geom_bodyid],
        finger=finger,
    )


def skill_privileged(st: SkillTables, d, contacts, priv):
    """``priv`` (``envs_mjx.env.Privileged``) with an articulation goal's fields from MuJoCo data
    ``d`` of N worlds (geom_xpos (N, ngeom, 3), qpos; MJX or NumPy, as ``libero_expert.privileged``
    reads) and ``contacts`` = (geoms (C, 2), world (C,), valid (C,)) (``libero_expert.mjx_contacts``
    or ``mujoco_contacts``): ``handle_pos`` (N, 3), ``skill_progress`` (N,) = sign * (q - threshold),
    ``handle_touch`` (N, 2): which fingers touch the moving part."""
    geoms, world, valid = contacts
    n = d.qpos.shape[0]
    part, finger = jnp.asarray(st.part), jnp.asarray(st.finger)
    a, b = geoms[:, 0], geoms[:, 1]
    f = jnp.where(part[a], finger[b], jnp.where(part[b], finger[a], -1))  # the finger on the part, or -1
    keep = valid & (f >= 0)
    w = jnp.where(keep, world, n)  # dropped rows go past the end
    touch = jnp.zeros((n, 2), bool).at[w, jnp.maximum(f, 0)].set(True, mode="drop")
    return priv.replace(
        handle_pos=d.geom_xpos[:, st.handle],
        skill_progress=st.sign * (d.qpos[:, st.qpos] - st.threshold),
        handle_touch=touch,
    )


def _refuse_skill(stem: str, task: libero_expert.Task, who: str) -> None:
    if task.skill is not None:
        raise libero_expert.UnsupportedGoal(
            f"{stem}: {who} run pick-and-place tasks; this goal is a {task.skill.kind} skill"
            + (" before a pick-and-place" if task.chained else "")
        )


def check_closed_loop(suite: str, tasks, conditions=()) -> None:
    """ValueError unless the closed loop (``corrector.loop`` with ``perturb``, the recovery
    directives and the scripted policies, all worded or built for pick-and-place; the rule teacher
    also reads articulation goals) runs these tasks of LIBERO's scenes under these conditions: a
    single pick-and-place goal each, and, where a condition shifts the goal, a receptacle that can
    move (LIBERO's fixtures and table regions are static). Builds each scene and reads its goal as
    the expert does (C MuJoCo, no compile)."""
    bad, static = [], []
    for task in tasks:
        sc = libero_scene.build(suite, task)
        if not _pick_and_place(sc):
            bad.append(str(task))
        elif sc.goal_owner not in sc.objects:
            static.append(str(task))
    if bad:
        raise ValueError(
            f"{suite} task(s) {', '.join(bad)} have no single pick-and-place goal (open a drawer, turn on the stove, "
            "put it in a closed drawer): "
            "the closed loop runs pick-and-place tasks; leave them out of --tasks"
        )
    shifts = [c for c in conditions if perturb.shifts_goal(c)]
    if static and shifts:
        raise ValueError(
            f"{suite} task(s) {', '.join(static)} put the object on a fixture or a table region, which LIBERO "
            f"holds static: {', '.join(shifts)} cannot shift their goal; leave those tasks or conditions out"
        )


def _pick_and_place(sc: libero_scene.LiberoScene) -> bool:
    """Whether the expert sees a plain pick-and-place (no drawer to open first, no knob)."""
    init = libero_data.init_states(sc.suite, sc.stem)[0]
    try:
        return libero_expert.task_consts(sc, libero_expert.tables(sc, init), init).skill is None
    except libero_expert.UnsupportedGoal:
        return False


def _footprint_radius(m: mujoco.MjModel, d: mujoco.MjData, body: int) -> float:
    """The largest horizontal distance from ``body`` to a corner of its subtree's collision box [m]
    (a fixture: its body frame is upright)."""
    centre, half = libero_expert.collision_box(m, d, body)
    return float(np.linalg.norm(np.abs(centre[:2]) + half[:2]))


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)
