"""Batched LIBERO-like environment over one task's MJX model (impl="warp").

Pure, jittable functions over a pytree `EnvState` holding a batch of `nworld` worlds:

    env = Env(scene, nworld=64)
    state = env.reset(keys)            # keys (N, 2): LIBERO-style placement + settling steps
    state = env.step(state, actions)   # actions (N, 7) in [-1, 1], one 20 Hz control step
    obs = env.observe(state)           # {"state": (N, 8)} exactly as openpi's LIBERO client builds it
    imgs = env.render(state, "verifier")  # {"agentview": (N, 112, 112, 3) uint8, ...}
    env.success(state)                 # (N,) bool, the BDDL goal
    env.privileged(state)              # `Privileged` for the teacher and the expert
    data = env.forward(data)           # kinematics and contacts again after editing qpos / mocap
    env.tables                         # `SceneTables`: body / qpos / dof / mocap indices, site frames

Per-world maths (placement sampling, the controller) are written for one world and `vmap`ped;
contacts are a global buffer in MJX-Warp (`contact__worldid`), so contact-based quantities are
computed batch-wide by scattering into per-world tables (`Env.touching`). `HostEnv` wraps an `Env`
with the host-side validation that jitted code cannot do (action shape, NaN/inf).

Several devices: `Env(scene, nworld, devices=jax.local_devices())` splits the worlds evenly over a
one-axis `jax.sharding.Mesh` ("worlds"). Every method that touches MJX-Warp (reset, step, success,
privileged, rendering) runs under `jax.shard_map`: each device steps its own `nworld / D` worlds
with its own contact buffers and its own render context (`mjx.create_render_context(devices=...)`),
exactly as a one-device env of that many worlds would; the state is one global pytree whose
leaves are the devices' pieces laid end to end along axis 0, so callers see `(nworld, ...)` arrays
as before and everything jitted over them (teacher, perturbations, verifier) is partitioned by XLA.
The warp-level leaves of `state.data` (contact buffers) are only meaningful per device: read them
through these methods, never directly.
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
from envs_mjx import robot, rotations
from envs_mjx.scene import Scene

SETTLE_STEPS = 10  # control steps with the gripper open after placement (openpi's num_steps_wait)
PLACE_CANDIDATES = 64  # rejection-sampling candidates per object
DROP_CLEARANCE = 0.002  # m, objects start this far above their support and settle
# m: an object inside a drawer rests this far toward the drawer's open end from the drawer's
# centre, so its far side clears the cabinet front and it lifts straight out (centred, a bowl's
# far rim sits under the carcass top).
DRAWER_OPEN_END = 0.025
GRIP_RATE = 0.25  # gripper command change per control step (robosuite: 0.01 per 2 ms substep x 25)
NACON_PER_WORLD = 128  # contact slots per world (MJX-Warp sizes this across all worlds)
NJMAX = 512  # constraint rows per world
NACCD_PER_WORLD = 32  # convex (GJK/EPA) contact slots per world; the default (= naconmax) needs 2 GB at 8192 worlds


@struct.dataclass
class EnvState:
    data: mjx.Data
    t: jax.Array  # (N,) int32 control steps since reset
    grip: jax.Array  # (N,) gripper command state in [-1, 1] (robosuite's rate-limited gripper)


@struct.dataclass
class Privileged:
    """Simulator ground truth for the teacher and the expert (shapes for a batch of N)."""

    obj_pos: jax.Array  # (N, K, 3) movable objects, `Scene.movable` order [m]
    obj_quat: jax.Array  # (N, K, 4) wxyz
    obj_vel: jax.Array  # (N, K, 3) linear velocity [m/s]
    fixture_pos: jax.Array  # (N, F, 3)
    fixture_yaw: jax.Array  # (N, F) rad
    goal_pos: jax.Array  # (N, 3) the goal region's / receptacle's centre [m]
    eef_pos: jax.Array  # (N, 3) grip site [m]
    eef_mat: jax.Array  # (N, 3, 3)
    eef_vel: jax.Array  # (N, 3) [m/s]
    fingers: jax.Array  # (N, 2) finger joint positions [m] (left >= 0, right <= 0)
    touching: jax.Array  # (N, K + F + 2, K + F + 2) bool: contact between tracked bodies
    # tracked body order: movable objects, fixtures, left finger, right finger
    rim_dir: jax.Array | None = None  # (N, 2) unit: where a rim grasp pinches the target's wall
    # (from its centre), where the scene chooses it per world; None: the expert's own choice
    # An articulation goal (open a drawer, turn a knob; `libero_env.skill_privileged`), None else:
    handle_pos: jax.Array | None = None  # (N, 3) the handle geom's centre: a drawer's bar, a knob's lever [m]
    skill_progress: jax.Array | None = None  # (N,) the driven joint past the goal's threshold, signed so
    # that larger is toward the goal: 0 at the threshold, positive where the test holds [m for a slide,
    # rad for a hinge]
    handle_touch: jax.Array | None = None  # (N, 2) bool: left, right finger touching the moving part
    # the handle is on (the drawer, the knob)


class Env:
    """One task's batched environment. Holds the compiled models; all methods are jitted.

    `devices`: None (the default device) or the devices to split the `nworld` worlds over (see the
    module docstring); `nworld` must then be a multiple of their number.
    """

    def __init__(self, scene: Scene, nworld: int, devices=None):
        if nworld < 1:
            raise ValueError(f"nworld must be >= 1, got {nworld}")
        devices = list(devices) if devices is not None else None
        if devices is not None and (not devices or nworld % len(devices)):
            raise ValueError(
                f"nworld {nworld} does not split evenly over {len(devices or [])} devices; "
                f"pass a multiple of the device count"
            )
        self.scene, self.nworld = scene, nworld
        self.devices = devices if devices is not None and len(devices) > 1 else None
        # Worlds per device: what the warp-level functions below see.
        self.local_nworld = nworld // len(self.devices) if self.devices else nworld
        self.mesh = Mesh(np.array(self.devices), ("worlds",)) if self.devices else None
        m = scene.model
        self.mj_model = m
        # Overflow warnings are per-step host callbacks that stall the GPU; `overflow` flags in
        # the data still record them (eval.bench reports them).
        self.mx = mjx.put_model(m, impl="warp").tree_replace({"opt._impl.warn_overflow": 0})
        self.ids = robot.robot_ids(m)
        self.cfg = scene.config.controller
        self._tables = SceneTables.build(scene)
        self._render_ctx: dict = {}
        self._to_openpi = jax.jit(images_mod.openpi_image)
        self.reset = self._per_device(self._reset)
        self.step = self._per_device(self._step)
        self._state_obs = jax.jit(self._observe)
        self.success = self._per_device(self._success)
        self.privileged = self._per_device(self._privileged)
        self.forward = self._per_device(self._forward)

    # --- what the closed loop reads of any env (``LiberoEnv`` has the same) ---------------------
    @property
    def prompt(self) -> str:
        """The instruction the policy gets: the BDDL `:language` text."""
        return self.scene.task.language

    def start(self, keys: jax.Array, episodes) -> EnvState:
        """The worlds' first states for episodes with reset keys (N, 2); the primitive scenes place
        their objects from the key alone, so ``episodes`` (N,) is not read."""
        return self.reset(keys)

    def set_data(self, state: EnvState, d: mjx.Data) -> EnvState:
        """``state`` with data ``d`` edited in place (objects moved): positions, contacts and
        sensors recomputed."""
        return state.replace(data=self.forward(d))

    def task_consts(self):
        """The scripted expert's constants of this task (``envs_mjx.expert.TaskConsts``)."""
        from envs_mjx import expert

        return expert.task_consts(self)

    def shift_geometry(self, cfg):
        """What ``envs_mjx.perturb`` needs to move this task's target and goal."""
        from envs_mjx import perturb

        return perturb.primitive_geometry(self, cfg)

    def _per_device(self, fn, replicated: int = 0):
        """jit(fn) on one device; with several, jit(shard_map(fn)): every argument but the last
        `replicated` and every output split along axis 0 over the mesh."""
        if self.mesh is None:
            return jax.jit(fn)

        def call(*args):
            n = len(args) - replicated
            specs = (PartitionSpec("worlds"),) * n + (PartitionSpec(),) * replicated
            return jax.shard_map(
                fn, mesh=self.mesh, in_specs=specs, out_specs=PartitionSpec("worlds"), check_vma=False
            )(*args)

        return jax.jit(call)

    @property
    def tables(self) -> SceneTables:
        """The scene's index tables and site frames (NumPy; what `predicates`, `perturb` and
        `expert` index the state with)."""
        return self._tables

    @property
    def sharding(self):
        """The world-axis sharding of batch arrays (None on one device)."""
        return NamedSharding(self.mesh, PartitionSpec("worlds")) if self.mesh is not None else None

    # --- reset ------------------------------------------------------------------------------
    def _reset(self, keys: jax.Array) -> EnvState:
        """keys (N, 2) -> settled state. Same key, same initial state."""
        m, n = self.mj_model, self.local_nworld
        d = jax.vmap(
            lambda _: mjx.make_data(
                m, impl="warp", naconmax=NACON_PER_WORLD * n, naccdmax=NACCD_PER_WORLD * n, njmax=NJMAX
            )
        )(jnp.arange(n))
        qpos, mocap_pos, mocap_quat = jax.vmap(self._sample_world)(keys)
        ctrl = jnp.tile(self._home_ctrl(), (n, 1))
        d = d.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat, ctrl=ctrl)
        state = EnvState(data=d, t=jnp.zeros(n, jnp.int32), grip=-jnp.ones(n))
        hold = jnp.tile(jnp.array([0, 0, 0, 0, 0, 0, -1.0]), (n, 1))
        state = jax.lax.fori_loop(0, SETTLE_STEPS, lambda _, s: self._step(s, hold), state)
        return state.replace(t=jnp.zeros(n, jnp.int32))

    def _home_ctrl(self):
        c = np.zeros(self.mj_model.nu, np.float32)
        c[self.ids.arm_act] = robot.INIT_QPOS
        c[self.ids.finger_act] = (robot.FINGER_RANGE, -robot.FINGER_RANGE)
        return jnp.asarray(c)

    def _sample_world(self, key):
        """One world's initial qpos (nq,), mocap_pos (nmocap, 3), mocap_quat (nmocap, 4)."""
        return self._tables.sample(key, self.scene)

    # --- step -------------------------------------------------------------------------------
    def _step(self, state: EnvState, action: jax.Array) -> EnvState:
        """One 20 Hz control step for every world; action (N, 7) LIBERO OSC_POSE in [-1, 1]."""
        action = jnp.clip(action, -1.0, 1.0)
        ctrl, grip = jax.vmap(self._control)(state.data.qpos, state.grip, action)
        prev = state.data.ctrl
        n_sub = self.scene.config.substeps

        # Servo targets ramp linearly from the previous to the new target over the substeps: a
        # step change would jerk the hand (~100 m/s^2), and MuJoCo's soft friction lets a grasped
        # object creep out of the pads under such accelerations.
        def substep(d, k):
            d = d.replace(ctrl=prev + (k + 1) / n_sub * (ctrl - prev))
            return jax.vmap(mjx.step, in_axes=(None, 0))(self.mx, d), None

        d = jax.lax.scan(substep, state.data, jnp.arange(n_sub, dtype=jnp.float32))[0]
        return EnvState(data=d, t=state.t + 1, grip=grip)

    def _forward(self, d: mjx.Data) -> mjx.Data:
        """Positions, contacts and sensors recomputed from qpos / mocap (after a direct edit)."""
        return jax.vmap(mjx.forward, in_axes=(None, 0))(self.mx, d)

    def _control(self, qpos, grip, action):
        """Per world: (qpos, gripper state, action (7,)) -> (ctrl (nu,), new gripper state).

        robosuite OSC_POSE with control_delta: position goal = current grip site + 0.05 * a[:3]
        (world frame), orientation goal = R(0.5 * a[3:6]) @ R_current; the IK solution becomes the
        joint servos' targets. The gripper command moves toward sign(a[6]) at GRIP_RATE per step.
        """
        q = qpos[self.ids.arm_qpos]
        pos, rot = robot.tcp_pose(q)
        pos_goal = pos + self.cfg.pos_scale * action[:3]
        rot_goal = rotations.axisangle_to_mat(self.cfg.rot_scale * action[3:6]) @ rot
        q_target = robot.ik_step(q, pos_goal, rot_goal, self.cfg)
        grip = jnp.clip(grip + GRIP_RATE * jnp.sign(action[6]), -1.0, 1.0)
        ctrl = jnp.zeros(self.mj_model.nu)
        ctrl = ctrl.at[self.ids.arm_act].set(q_target)
        ctrl = ctrl.at[self.ids.finger_act].set(robot.gripper_target(grip))
        return ctrl, grip

    # --- observation ------------------------------------------------------------------------
    def observe(self, state: EnvState, images: str | None = None) -> dict:
        """{"state": (N, 8)} plus, on request, both views:

        images="policy": {"agentview", "wrist"}: (N, 224, 224, 3) uint8 in openpi's format (256x256
          render, mirrored as openpi's 180-degree rotation of robosuite's frames, resized to 224);
        images="verifier": {"agentview", "wrist"}: (N, 112, 112, 3) uint8 upright renders.
        Only the requested views are rendered.
        """
        obs = self._state_obs(state)
        if images is None:
            return obs
        if images == "policy":
            views = self.render(state, images_mod.POLICY_RENDER)
            views = {k: self._to_openpi(v) for k, v in views.items()}
        elif images == "verifier":
            views = self.render(state, images_mod.VERIFIER_RES)
        else:
            raise ValueError(f"images={images!r}; expected None, 'policy' or 'verifier'")
        obs["agentview"], obs["wrist"] = views["agentview"], views["robot0_eye_in_hand"]
        return obs

    def _observe(self, state: EnvState) -> dict:
        """{"state": (N, 8)}: grip-site position (3), hand axis-angle (3), finger qpos (2) - the
        layout of openpi's LIBERO `observation/state`."""
        d = state.data
        eef = d.site_xpos[:, self.ids.tcp_site]
        hand_quat = d.xquat[:, self.ids.hand_body]
        hand_quat = jnp.where(hand_quat[:, :1] < 0, -hand_quat, hand_quat)
        aa = rotations.quat_to_axisangle(hand_quat)
        fingers = d.qpos[:, self.ids.finger_qpos]
        return {"state": jnp.concatenate([eef, aa, fingers], axis=-1)}

    # --- rendering --------------------------------------------------------------------------
    def render_context(self, res: int, cameras=("agentview", "robot0_eye_in_hand")):
        """A (cached) MJX batch render context for `local_nworld` worlds per device at res x res."""
        key = (res, tuple(cameras))
        if key not in self._render_ctx:
            cam_ids = [self.mj_model.camera(c).id for c in cameras]
            on = [i in cam_ids for i in range(self.mj_model.ncam)]
            render = functools.partial(self._render_batch, cam_ids=tuple(cam_ids))
            # Warp looks a render context up by its own device, and the host-platform devices
            # that stand in for GPUs in CPU tests are all one Warp CPU device: their shards would
            # share one context's buffers concurrently. So there the shards render one by one.
            gpus = self.devices is not None and any(d.platform != "cpu" for d in self.devices)
            rc = mjx.create_render_context(
                self.mj_model,
                nworld=self.local_nworld,
                cam_res=(res, res),
                devices=_warp_devices(self.devices) if gpus else None,
                render_rgb=on,
                render_depth=[False] * self.mj_model.ncam,
                use_textures=False,
                use_shadows=False,
            )
            if self.devices is None or gpus:
                fn = self._per_device(render, replicated=1)
            else:
                fn = functools.partial(_shard_by_shard, jax.jit(render), self.devices)
            self._render_ctx[key] = (rc, fn)
        return self._render_ctx[key]

    def _render_batch(self, data, rc, cam_ids):
        def one(d):
            d = mjx.refit_bvh(self.mx, d, rc)
            pixels, _, d = mjx.render(self.mx, d, rc)
            return jnp.stack([mjx.get_rgb(rc, c, pixels) for c in cam_ids])

        img = jax.vmap(one)(data)
        return jnp.clip(img * 255.0 + 0.5, 0, 255).astype(jnp.uint8)

    def render(self, state: EnvState, res: int, cameras=("agentview", "robot0_eye_in_hand")) -> dict:
        """{camera: (N, res, res, 3) uint8}, upright images (row 0 at the top)."""
        rc, fn = self.render_context(res, cameras)
        img = fn(state.data, rc.pytree())
        return {c: img[:, i] for i, c in enumerate(cameras)}

    # --- privileged state, success ----------------------------------------------------------
    def touching(self, d: mjx.Data) -> jax.Array:
        """(n, B, B) bool: which tracked bodies touch (`Privileged.touching`), from the contact
        buffer of one device's n = `local_nworld` worlds. Call it inside a per-device function
        (`success`, `privileged` and what they call, e.g. `predicates`); elsewhere read
        `privileged(state).touching`."""
        tb = self._tables
        impl = d._impl
        nacon = impl.nacon[0]
        idx = jnp.arange(impl.contact__geom.shape[0])
        valid = (idx < nacon) & (impl.contact__dist <= 0.0)
        g = impl.contact__geom
        track = jnp.asarray(tb.geom_track)
        a, b = track[g[:, 0]], track[g[:, 1]]
        valid = valid & (a >= 0) & (b >= 0)
        n = self.local_nworld  # contacts are per device (see the module docstring)
        w = jnp.where(valid, impl.contact__worldid, n)  # out-of-range rows are dropped
        table = jnp.zeros((n, tb.ntrack, tb.ntrack), jnp.int32)
        a, b = jnp.maximum(a, 0), jnp.maximum(b, 0)
        table = table.at[w, a, b].add(1, mode="drop").at[w, b, a].add(1, mode="drop")
        return table > 0

    def _privileged(self, state: EnvState) -> Privileged:
        d, tb = state.data, self._tables
        obj = tb.obj_body
        fix = tb.fix_body
        return Privileged(
            obj_pos=d.xpos[:, obj],
            obj_quat=d.xquat[:, obj],
            obj_vel=d.qvel[:, tb.obj_dof],
            fixture_pos=d.xpos[:, fix],
            fixture_yaw=rotations.quat_yaw(d.xquat[:, fix]),
            goal_pos=self._goal_pos(d),
            eef_pos=d.site_xpos[:, self.ids.tcp_site],
            eef_mat=d.site_xmat[:, self.ids.tcp_site],
            eef_vel=_site_vel(d, self.ids, int(self.mj_model.body_rootid[self.ids.hand_body])),
            fingers=d.qpos[:, self.ids.finger_qpos],
            touching=self.touching(d),
        )

    def _goal_pos(self, d):
        tb = self._tables
        if tb.goal_site >= 0:
            return d.site_xpos[:, tb.goal_site]
        return d.xpos[:, tb.goal_body]

    def _success(self, state: EnvState) -> jax.Array:
        from envs_mjx import predicates

        return predicates.goal_satisfied(self, state)


def _site_vel(d, ids, root_body):
    """(N, 3) linear velocity of the grip site [m/s]. `cvel` is a spatial velocity (angular,
    linear) about the subtree centre of mass of the body's kinematic root."""
    cvel = d.cvel[:, ids.hand_body]
    arm = d.site_xpos[:, ids.tcp_site] - d.subtree_com[:, root_body]
    return cvel[:, 3:] + jnp.cross(cvel[:, :3], arm)


class SiteFrame(NamedTuple):
    """Where an object's or fixture's site sits on it (read at qpos0, the owner unrotated at the origin)."""

    owner: str  # the instance the site belongs to
    local: np.ndarray  # (3,) site centre in the owner's frame [m]
    half: np.ndarray  # (3,) the site's half size [m]
    joint_qpos: int  # qpos address of the drawer slide joint the site rides on; -1: none
    axis: np.ndarray  # (3,) that joint's axis in the owner's frame (zeros without one)


@dataclasses.dataclass(frozen=True)
class SceneTables:
    """Index tables and placement data derived once from the scene (NumPy, closed over by jit),
    `Env.tables`. K movable objects in `Scene.movable` order, F fixtures in `Scene.fixtures` order."""

    obj_body: np.ndarray  # (K,) body id of each movable object
    obj_qpos: np.ndarray  # (K,) qpos address of each free joint
    obj_dof: np.ndarray  # (K, 3) linear dof indices
    fix_body: np.ndarray  # (F,) body id of each fixture
    fix_mocap: np.ndarray  # (F,) mocap index of each fixture
    geom_track: np.ndarray  # (ngeom,) tracked body index (`Privileged.touching` order) or -1
    ntrack: int  # tracked bodies: K + F + 2 fingers
    site_local: dict  # site name -> `SiteFrame`, for the sites of objects and fixtures
    joint_qpos: dict  # drawer joint name -> qpos address
    qpos0: np.ndarray  # (nq,) qpos before placement: the arm at home, the fingers open
    goal_site: int  # site id of the goal region, or -1 when the goal is a body
    goal_body: int  # body id of the goal object, or -1 when the goal is a site

    @staticmethod
    def build(scene: Scene) -> SceneTables:
        m = scene.model
        obj_body = np.array([m.body(n).id for n in scene.movable], np.int32)
        obj_qpos = np.array([m.joint(f"{n}_joint").qposadr[0] for n in scene.movable], np.int32)
        obj_dof = np.array([m.joint(f"{n}_joint").dofadr[0] + np.arange(3) for n in scene.movable], np.int32)
        fix_body = np.array([m.body(n).id for n in scene.fixtures], np.int32)
        fix_mocap = np.array([m.body_mocapid[b] for b in fix_body], np.int32)
        ids = robot.robot_ids(m)
        track_bodies = list(obj_body) + list(fix_body) + [m.body("left_finger").id, m.body("right_finger").id]
        root_of = {}
        for i, b in enumerate(track_bodies):
            root_of[b] = i
        geom_track = np.full(m.ngeom, -1, np.int32)
        for gid in range(m.ngeom):
            b = m.geom_bodyid[gid]
            # Geoms of drawer bodies count as their cabinet's.
            while b not in root_of and b != 0 and m.body_parentid[b] != 0:
                b = m.body_parentid[b]
            if b in root_of and m.geom_contype[gid]:
                geom_track[gid] = root_of[b]
        # Site offsets in their owner's frame at qpos0 (owners are unrotated at qpos0).
        d = mujoco.MjData(m)
        d.qpos[:] = m.qpos0
        for f in scene.fixtures:
            d.mocap_pos[m.body_mocapid[m.body(f).id]] = 0
            d.mocap_quat[m.body_mocapid[m.body(f).id]] = (1, 0, 0, 0)
        for adr in obj_qpos:
            d.qpos[adr : adr + 7] = (0, 0, 0, 1, 0, 0, 0)
        mujoco.mj_kinematics(m, d)
        site_local, joint_qpos = {}, {}
        for inst, info in scene.infos.items():
            for s in info.sites:
                sid = m.site(f"{inst}_{s}").id
                jadr, axis = -1, np.zeros(3)
                sbody = m.site_bodyid[sid]
                if m.body_jntnum[sbody] == 1 and m.jnt_type[m.body_jntadr[sbody]] == mujoco.mjtJoint.mjJNT_SLIDE:
                    j = m.body_jntadr[sbody]
                    jadr, axis = int(m.jnt_qposadr[j]), d.xaxis[j].copy()
                site_local[f"{inst}_{s}"] = SiteFrame(
                    inst, d.site_xpos[sid].copy(), m.site_size[sid].copy(), jadr, axis
                )
        for j in range(m.njnt):
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE and m.joint(j).name.endswith("_level"):
                joint_qpos[m.joint(j).name] = int(m.jnt_qposadr[j])
        qpos0 = m.qpos0.copy()
        qpos0[ids.arm_qpos] = robot.INIT_QPOS
        qpos0[ids.finger_qpos] = (robot.FINGER_RANGE, -robot.FINGER_RANGE)
        goal_site = m.site(scene.goal).id if _has_site(m, scene.goal) else -1
        goal_body = m.body(scene.goal).id if goal_site < 0 else -1
        return SceneTables(
            obj_body,
            obj_qpos,
            obj_dof,
            fix_body,
            fix_mocap,
            geom_track,
            len(track_bodies),
            site_local,
            joint_qpos,
            qpos0,
            goal_site,
            goal_body,
        )

    def sample(self, key, scene: Scene):
        """One world's (qpos, mocap_pos, mocap_quat) from the placement plan."""
        infos, surface = scene.infos, scene.layout.surface_z
        qpos = jnp.asarray(self.qpos0, jnp.float32)
        nm = len(self.fix_mocap)
        mocap_pos = jnp.zeros((nm, 3))
        mocap_quat = jnp.tile(jnp.array([1.0, 0, 0, 0]), (nm, 1))
        pose: dict[str, tuple[jax.Array, jax.Array]] = {}  # instance -> (pos (3,), yaw)
        joints: dict[int, jax.Array] = {}
        on_surface: list[tuple[jax.Array, float]] = []  # (xy, radius) of things on the arena surface
        keys = jax.random.split(key, len(scene.plan) + 1)
        for k, step in zip(keys, scene.plan):
            if step.kind == "joint":
                q = jax.random.uniform(k, (), minval=step.lo[0], maxval=step.hi[0])
                adr = self.joint_qpos[step.name]
                joints[adr] = q
                qpos = qpos.at[adr].set(q)
                continue
            info = infos[step.name]
            z_half = info.half_extents[2] if info.movable else 0.0
            ky, kp = jax.random.split(k)
            yaw = jax.random.uniform(ky, (), minval=step.yaw[0], maxval=step.yaw[1])
            if step.kind == "region":
                cand = jax.random.uniform(
                    kp, (PLACE_CANDIDATES, 2), minval=jnp.array(step.lo), maxval=jnp.array(step.hi)
                )
                clearance = jnp.full(PLACE_CANDIDATES, jnp.inf)
                for xy, r in on_surface:
                    clearance = jnp.minimum(clearance, jnp.linalg.norm(cand - xy, axis=-1) - (r + info.radius))
                pick = jnp.argmax(jnp.where(clearance >= 0, 1.0, 0.0) * 1e3 + jnp.minimum(clearance, 0.0))
                xy = cand[pick]
                on_surface.append((xy, info.radius))
                pos = jnp.array([xy[0], xy[1], surface + z_half + DROP_CLEARANCE])
            else:
                if step.kind == "stack":
                    ref_pos, _ = pose[step.ref]
                    ref_info = infos[step.ref]
                    pos = ref_pos + jnp.array([0.0, 0.0, ref_info.top + z_half + DROP_CLEARANCE])
                else:
                    centre, half = self._site_world(step.ref, pose, joints)
                    if step.kind == "site":  # LIBERO samples within +-size/2 of the site
                        off = jax.random.uniform(kp, (2,), minval=-half[:2] / 2, maxval=half[:2] / 2)
                        pos = centre + jnp.array([off[0], off[1], half[2] + z_half + DROP_CLEARANCE])
                    else:  # inside: centred (toward the open end of a drawer), resting on the site's floor
                        pos = centre + jnp.array([0.0, 0.0, -half[2] + z_half + DROP_CLEARANCE])
                        pos = pos + self._opening(step.ref, pose) * DRAWER_OPEN_END
            pose[step.name] = (pos, yaw)
            quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
            if info.movable:
                adr = self.obj_qpos[scene.movable.index(step.name)]
                qpos = qpos.at[adr : adr + 3].set(pos).at[adr + 3 : adr + 7].set(quat)
            else:
                i = scene.fixtures.index(step.name)
                mocap_pos = mocap_pos.at[i].set(pos)
                mocap_quat = mocap_quat.at[i].set(quat)
        return qpos, mocap_pos, mocap_quat

    def _opening(self, site, pose) -> jax.Array:
        """(3,) world unit vector a site's drawer opens toward (zeros for a site on no slide joint)."""
        owner, _, _, jadr, axis = self.site_local[site]
        if jadr < 0 or not np.any(axis):
            return jnp.zeros(3)
        _, yaw = pose[owner]
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return -(rz @ jnp.asarray(axis, jnp.float32))  # drawers open toward -axis (objects.CABINET_DRAWER_RANGE)

    def _site_world(self, site, pose, joints):
        owner, local, half, jadr, axis = self.site_local[site]
        opos, yaw = pose[owner]
        q = joints.get(jadr, 0.0) if jadr >= 0 else 0.0
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return opos + rz @ (jnp.asarray(local) + jnp.asarray(axis) * q), jnp.asarray(half)


def _has_site(m, name):
    try:
        m.site(name)
        return True
    except KeyError:
        return False


def pick_devices(spec: str) -> list:
    """A `--devices` value: 'all' or a count N -> the first N local JAX devices (ValueError if
    this process has fewer)."""
    local = jax.local_devices()
    if str(spec).strip() == "all":
        return local
    try:
        n = int(spec)
    except ValueError:
        raise ValueError(f"--devices takes a count or 'all', got {spec!r}") from None
    if not 1 <= n <= len(local):
        raise ValueError(
            f"--devices {n}: this process sees {len(local)} local device(s) ({local[0].platform}); "
            f"pass 1..{len(local)} or all"
        )
    return local[:n]


def _shard_by_shard(fn, devices, data, *args):
    """fn over each device's piece of a world-sharded pytree in turn, on that device (every leaf's
    axis 0 holds the devices' pieces end to end), concatenated along axis 0."""
    n = len(devices)

    def piece(i):
        return jax.device_put(
            jax.tree.map(lambda x: x[i * (x.shape[0] // n) : (i + 1) * (x.shape[0] // n)], data), devices[i]
        )

    return jnp.concatenate([jax.device_put(fn(piece(i), *args), devices[0]) for i in range(n)])


def _warp_devices(devices):
    """Warp device names of JAX GPU devices: one render context each."""
    return [f"cuda:{d.local_hardware_id}" for d in devices]


class HostEnv:
    """Host-side wrapper: validates actions before they reach the jitted step."""

    def __init__(self, env: Env):
        self.env = env

    def reset(self, seeds) -> EnvState:
        seeds = np.asarray(seeds)
        if seeds.shape != (self.env.nworld,):
            raise ValueError(f"reset takes one seed per world: got shape {seeds.shape}, expected ({self.env.nworld},)")
        keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, jnp.uint32))
        return self.env.reset(keys)

    def step(self, state: EnvState, actions) -> EnvState:
        a = np.asarray(actions)
        expected = (self.env.nworld, 7)
        if a.shape != expected:
            raise ValueError(
                f"actions have shape {a.shape}; expected {expected} (one LIBERO 7-D action per world: "
                "dx dy dz [x0.05 m], droll dpitch dyaw [x0.5 rad], gripper -1 open / +1 close)"
            )
        if not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a).all(axis=1)).ravel()
            raise ValueError(f"actions for worlds {bad.tolist()[:10]} contain NaN or inf; refusing to step")
        return self.env.step(state, jnp.asarray(a, jnp.float32))


def make(
    suite: str,
    task: int,
    nworld: int,
    devices=None,
    scenes: str = "primitive",
    scene_config=None,
    init_states: str = "libero",
):
    """The batched env of one task: ``Env`` over the primitive scene (``scene_config``: an
    ``envs_mjx.scene.SceneConfig``, None the default) or ``libero_env.LiberoEnv`` over LIBERO's own
    (``scenes="libero"``; ``init_states`` "libero", "sampled" or "mixed"). Both give the closed loop the same
    surface (``Env``'s docstring)."""
    from envs_mjx import suites

    if scenes not in suites.SCENES:
        raise ValueError(f"unknown scenes {scenes!r}; choose from {', '.join(suites.SCENES)}")
    if scenes == "libero":
        from envs_mjx.libero_env import LiberoEnv

        return LiberoEnv(suite, task, nworld=nworld, devices=devices, init_states=init_states)
    from envs_mjx import scene

    return Env(scene.build_scene(suites.load(suite, task), scene_config or scene.SceneConfig()), nworld, devices)


def select_worlds(mask, new, old):
    """Leaf-wise `where(mask, new, old)` over the leading world axis of two pytrees of the same
    structure: mask (N,) bool picks `new`'s worlds (e.g. worlds that start a new episode). Leaves
    without a leading world axis (shared by all worlds) are kept from `old`."""
    mask = jnp.asarray(mask)
    n = mask.shape[0]

    def pick(a, b):
        if jnp.ndim(a) == 0 or jnp.shape(a)[0] != n:
            return b
        return jnp.where(mask.reshape((-1,) + (1,) * (jnp.ndim(a) - 1)), a, b)

    return jax.tree.map(pick, new, old)
