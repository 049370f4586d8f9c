"""Privileged scripted expert: solves LIBERO-Object / LIBERO-Spatial pick-and-place tasks with
LIBERO-format actions, batched and jitted.

It reads ground truth (`Env.privileged`) every step, so it follows a moved target or goal. Phases:

    APPROACH -> DESCEND -> CLOSE -> LIFT -> MOVE -> LOWER -> RELEASE -> RETREAT -> DONE

A grasp that closes on nothing, or an object that leaves the hand while carried, sends the phase
back to APPROACH. Body grasps close across the object's narrow horizontal axis; rim grasps (bowls)
pinch the wall nearest the robot (or, for a bowl in a drawer, the side wall facing the robot).
"""

from __future__ import annotations

import dataclasses
import enum

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_mjx import perturb, robot, rotations
from envs_mjx.env import Env, Privileged


class Phase(enum.IntEnum):
    APPROACH = 0
    DESCEND = 1
    CLOSE = 2
    LIFT = 3
    MOVE = 4
    LOWER = 5
    RELEASE = 6
    RETREAT = 7
    DONE = 8


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    hover: float = 0.08  # m above the grasp point before descending
    pos_gain: float = 0.8  # fraction of the remaining error commanded per step
    carry_speed: float = 0.6  # max |action| on translation while holding an object
    lift_speed: float = 0.3  # max |action| while lifting: a fast lift makes rim grasps slip
    descend_speed: float = 0.3  # max |action| descending onto the object: a hand drifting under
    # action noise then nudges it instead of knocking it away, and a query can still re-centre it
    rot_gain: float = 0.8
    reach_tol: float = 0.01  # m
    descend_tol: float = 0.008  # m
    rot_tol: float = 0.08  # rad
    # A phase's tolerances widen by one multiple every `tol_growth` steps spent in it. Under action
    # noise the hand wanders ~1 cm per axis between two queries, so a fixed 1 cm test is rarely met at
    # a query and every phase ran into its timeout; widening lets it move on once the hand is as
    # close as it gets. 0: fixed tolerances.
    tol_growth: int = 10
    close_steps: int = 10  # gripper full swing takes 8 steps
    # End CLOSE at the first step both fingers touch the target (after `min_close_steps`) rather
    # than after `close_steps`: the fingers stop at contact, and a hand that then stands still and
    # closed for the rest of the count looks the same as at the lift's first step, so a policy
    # learning from the expert sees one state labelled both "wait" and "lift" (and stalls there).
    close_on_grip: bool = False
    min_close_steps: int = 3
    release_steps: int = 8
    lift_clearance: float = 0.04  # m between the carried object's bottom and the goal's top
    place_clearance: float = 0.012  # m above the goal surface when releasing
    lost_dist: float = 0.04  # m: object this far from where the grasp held it -> lost
    empty_gap: float = 0.004  # m: jaw gap below this after closing -> empty grasp
    phase_timeout: int = 60  # control steps in one phase before moving on / retrying
    settle_steps: int = 6  # LOWER: steps before a stalled descent counts as resting on the goal
    rest_speed: float = 0.01  # m/s
    rim_inset: float = 0.004  # m inside the outer wall for rim grasps
    rim_below_top: float = 0.012  # m below the rim top for the pad centre
    # Closed-loop habits of the privileged expert. The stand-in VLA (corrector.policy.scripted)
    # turns them off: it believes the object sits in the hand as grasped, and never self-corrects.
    track_held: bool = True  # aim the place at the carried object's current offset in the hand
    check_grasp: bool = True  # an empty grasp sends it back to APPROACH
    retry: bool = True  # an object lost while carried sends it back to APPROACH


@struct.dataclass
class ExpertState:
    phase: jax.Array  # (N,) int32
    timer: jax.Array  # (N,) int32 steps in the current phase
    offset: jax.Array  # (N, 3) object centre - grip site, recorded at grasp [m]
    grasp_z: jax.Array  # (N,) grip-site height at grasp [m]


@dataclasses.dataclass(frozen=True)
class TaskConsts:
    """What the expert needs of a task besides the privileged state (`task_consts`)."""

    target: int  # index into Scene.movable
    half: tuple[float, float, float]  # the target's half extents [m]
    grasp: str  # the target's grasp style (`objects.ObjectInfo.grasp`: "body" or "rim")
    goal_is_site: bool  # the goal is a region site (else an object)
    goal_half_z: float  # site half height, or the goal object's top above its origin
    rim_dir: tuple[float, float] | None  # fixed rim direction (bowl in a drawer), else toward robot
    robot_xy: tuple[float, float]
    surface_z: float  # m, the support surface
    # The hand pointing down at yaw 0 (rotation of the eef frame, rows world), and the axis the
    # fingers close along in the eef frame: the port's robot and robosuite's Panda differ here.
    down: tuple = tuple(map(tuple, np.diag([1.0, -1.0, -1.0])))
    finger_axis: tuple[float, float, float] = (0.0, 1.0, 0.0)


def task_consts(env: Env) -> TaskConsts:
    """The task constants of `env`'s scene: target, its grasp, goal geometry, rim direction."""
    sc = env.scene
    info = sc.infos[sc.target]
    goal_is_site = sc.goal not in sc.infos
    if goal_is_site:
        goal_half_z = float(env.mj_model.site(sc.goal).size[2])
    else:
        goal_half_z = float(sc.infos[sc.goal].top)
    rim_dir = None
    for step in sc.plan:
        if step.name == sc.target and step.kind == "inside":
            frame = env.tables.site_local[step.ref]
            owner, axis = frame.owner, frame.axis
            place = [p for p in sc.plan if p.name == owner][0]
            yaw = float(np.mean(place.yaw))
            c, s = np.cos(yaw), np.sin(yaw)
            out = -np.array([[c, -s], [s, c]]) @ axis[:2]  # drawers open toward -axis
            # Pinch the side wall, not the one toward the opening: the outer finger would land on
            # the drawer's front panel. Of the two sides, the one facing the robot.
            side = np.array([-out[1], out[0]]) / np.linalg.norm(out)
            to_robot = np.asarray(sc.layout.robot_base[:2]) - (np.add(place.lo, place.hi) / 2)[:2]
            rim_dir = tuple(side if side @ to_robot >= 0 else -side)
    return TaskConsts(
        sc.movable.index(sc.target),
        info.half_extents,
        info.grasp,
        goal_is_site,
        goal_half_z,
        rim_dir,
        tuple(sc.layout.robot_base[:2]),
        sc.layout.surface_z,
    )


def init_state(n: int) -> ExpertState:
    return ExpertState(
        phase=jnp.zeros(n, jnp.int32), timer=jnp.zeros(n, jnp.int32), offset=jnp.zeros((n, 3)), grasp_z=jnp.zeros(n)
    )


def make_policy(env: Env, cfg: ExpertConfig = ExpertConfig()):
    """Returns a jitted `act(priv, expert_state) -> (actions (N, 7), expert_state)`."""
    k = task_consts(env)
    fn = jax.vmap(lambda p, s: act_one(p, s, k, cfg))

    @jax.jit
    def act(priv: Privileged, state: ExpertState):
        return fn(priv, state)

    return act


def _yaw_for_axis(u, current_yaw, k: TaskConsts):
    """Hand yaw (about world z, from `k.down`) whose finger axis is parallel to u (2,), the one of
    the two (pi apart) closest to the current."""
    f = (np.asarray(k.down) @ np.asarray(k.finger_axis))[:2]  # the finger axis in the world at yaw 0
    psi = jnp.angle(jnp.exp(1j * (jnp.arctan2(u[1], u[0]) - np.arctan2(f[1], f[0]))))
    alt = psi - jnp.pi * jnp.sign(psi)
    d0 = jnp.abs(jnp.angle(jnp.exp(1j * (psi - current_yaw))))
    d1 = jnp.abs(jnp.angle(jnp.exp(1j * (alt - current_yaw))))
    return jnp.where(d0 <= d1, psi, alt)


def act_one(p: Privileged, s: ExpertState, k: TaskConsts, cfg: ExpertConfig, sees: jax.Array = True):
    """One world: privileged state (unbatched) -> (action (7,), new ExpertState).

    `sees=False` freezes the transitions that need to see a position reached (the open-loop steps
    of a planned chunk, see corrector.policy.scripted); timers still run."""
    obj = p.obj_pos[k.target]
    obj_yaw = rotations.quat_yaw(p.obj_quat[k.target])
    eef, rot = p.eef_pos, p.eef_mat
    down = jnp.asarray(k.down, rot.dtype)
    rel = rot @ down.T  # the hand's rotation from pointing down at yaw 0
    hand_yaw = jnp.arctan2(rel[1, 0], rel[0, 0])
    hx, hy, hz = k.half

    # Grasp point and finger axis.
    if k.grasp == "rim":
        if p.rim_dir is not None:
            u = p.rim_dir
        elif k.rim_dir is not None:
            u = jnp.asarray(k.rim_dir)
        else:
            d = jnp.asarray(k.robot_xy) - obj[:2]
            u = d / (jnp.linalg.norm(d) + 1e-9)
        r = hx - cfg.rim_inset
        grasp = jnp.array([obj[0] + r * u[0], obj[1] + r * u[1], obj[2] + hz - cfg.rim_below_top])
        axis = u
    else:
        c, sn = jnp.cos(obj_yaw), jnp.sin(obj_yaw)
        narrow_local = jnp.array([0.0, 1.0]) if hy <= hx else jnp.array([1.0, 0.0])
        axis = jnp.array([[c, -sn], [sn, c]]) @ narrow_local
        grasp_z = jnp.maximum(obj[2], obj[2] + hz - 0.035)  # the hand must clear the object's top
        grasp = jnp.array([obj[0], obj[1], grasp_z])
    yaw_goal = _yaw_for_axis(axis, hand_yaw, k)
    cy, sy = jnp.cos(yaw_goal), jnp.sin(yaw_goal)
    rot_goal = jnp.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]]) @ down

    # Goal geometry.
    goal = p.goal_pos
    goal_top = goal[2] + k.goal_half_z
    goal_floor = goal[2] - k.goal_half_z if k.goal_is_site else goal[2] + k.goal_half_z
    below = s.offset[2] - hz  # object bottom relative to the grip site (negative)
    carry_z = goal_top + cfg.lift_clearance - below
    # Carry above the goal, above the surface, and at least `hover` above where the object was
    # picked (out of a drawer, off the cabinet top).
    carry_z = jnp.maximum(carry_z, jnp.maximum(k.surface_z + 2 * hz, s.grasp_z) + cfg.hover)
    # Where to put the hand so the object lands on the goal: from the object's offset in the hand
    # as it is now (a carried object swings and slips a little), or as it was at the grasp.
    holding = (s.phase >= Phase.LIFT) & (s.phase <= Phase.LOWER)  # carrying in this step's phase
    held_xy = jnp.where(cfg.track_held & holding, (obj - eef)[:2], s.offset[:2])
    place_xy = goal[:2] - held_xy
    place_z = goal_floor + cfg.place_clearance - below

    phase, timer = s.phase, s.timer
    gap = p.fingers[0] - p.fingers[1]
    held_err = jnp.linalg.norm(obj - (eef + s.offset))
    rot_err = jnp.linalg.norm(rotations.rot_error(rot_goal, rot))

    targets = jnp.stack(
        [
            grasp + jnp.array([0.0, 0.0, cfg.hover]),  # APPROACH
            grasp,  # DESCEND
            grasp,  # CLOSE
            jnp.array([eef[0], eef[1], carry_z]),  # LIFT
            jnp.array([place_xy[0], place_xy[1], carry_z]),  # MOVE
            jnp.array([place_xy[0], place_xy[1], place_z]),  # LOWER
            eef,  # RELEASE
            jnp.array([eef[0], eef[1], place_z + 0.12]),  # RETREAT
            eef,  # DONE
        ]
    )
    target = targets[phase]
    err = target - eef
    dist = jnp.linalg.norm(err)
    xy_err = jnp.linalg.norm(err[:2])
    timeout = timer >= cfg.phase_timeout
    grow = 1.0 + timer / cfg.tol_growth if cfg.tol_growth > 0 else 1.0
    reach_tol, descend_tol, rot_tol = grow * cfg.reach_tol, grow * cfg.descend_tol, grow * cfg.rot_tol

    nxt = phase
    nxt = jnp.where(
        sees
        & (phase == Phase.APPROACH)
        & (((xy_err < reach_tol) & (jnp.abs(err[2]) < 2 * reach_tol) & (rot_err < rot_tol) & (gap > 0.07)) | timeout),
        Phase.DESCEND,
        nxt,
    )
    nxt = jnp.where(sees & (phase == Phase.DESCEND) & ((dist < descend_tol) | timeout), Phase.CLOSE, nxt)
    closed = timer >= cfg.close_steps
    if cfg.close_on_grip:
        left = p.touching.shape[-1] - 2  # tracked bodies: ..., left finger, right finger
        gripped = p.touching[k.target, left] & p.touching[k.target, left + 1]
        closed = closed | (gripped & (timer >= cfg.min_close_steps))
    empty = closed & (gap < cfg.empty_gap)
    nxt = jnp.where((phase == Phase.CLOSE) & closed & ~empty, Phase.LIFT, nxt)
    if cfg.check_grasp:  # judged on what is seen: a planner's finger model always closes fully
        nxt = jnp.where(sees & (phase == Phase.CLOSE) & empty, Phase.APPROACH, nxt)
    else:
        nxt = jnp.where((phase == Phase.CLOSE) & empty, Phase.LIFT, nxt)
    nxt = jnp.where(sees & (phase == Phase.LIFT) & ((jnp.abs(err[2]) < 2 * reach_tol) | timeout), Phase.MOVE, nxt)
    nxt = jnp.where(sees & (phase == Phase.MOVE) & ((xy_err < reach_tol) | timeout), Phase.LOWER, nxt)
    resting = (timer > cfg.settle_steps) & (jnp.abs(p.eef_vel[2]) < cfg.rest_speed)  # object sits on the goal
    nxt = jnp.where(sees & (phase == Phase.LOWER) & ((dist < reach_tol) | resting | timeout), Phase.RELEASE, nxt)
    if cfg.retry:
        nxt = jnp.where(holding & (held_err > cfg.lost_dist), Phase.APPROACH, nxt)
    nxt = jnp.where((phase == Phase.RELEASE) & (timer >= cfg.release_steps), Phase.RETREAT, nxt)
    nxt = jnp.where(sees & (phase == Phase.RETREAT) & ((dist < 2 * cfg.reach_tol) | timeout), Phase.DONE, nxt)

    grasped = (phase == Phase.CLOSE) & (nxt == Phase.LIFT)
    offset = jnp.where(grasped, obj - eef, s.offset)
    grasp_z = jnp.where(grasped, eef[2], s.grasp_z)
    new_timer = jnp.where(nxt == phase, timer + 1, 0)

    limit = jnp.where(phase == Phase.LIFT, cfg.lift_speed, jnp.where(holding, cfg.carry_speed, 1.0))
    limit = jnp.where(phase == Phase.DESCEND, cfg.descend_speed, limit)
    dpos = jnp.clip(cfg.pos_gain * err / robot.ControllerConfig.pos_scale, -limit, limit)
    drot = jnp.clip(cfg.rot_gain * rotations.rot_error(rot_goal, rot) / robot.ControllerConfig.rot_scale, -1.0, 1.0)
    drot = jnp.where(phase >= Phase.LIFT, drot * 0.5, drot)  # keep the carried object steady
    close = (phase >= Phase.CLOSE) & (phase <= Phase.LOWER)
    grip = jnp.where(close, 1.0, -1.0)
    action = jnp.concatenate([dpos, drot, grip[None]])
    return action, ExpertState(
        phase=nxt.astype(jnp.int32), timer=new_timer.astype(jnp.int32), offset=offset, grasp_z=grasp_z
    )


def rollout(
    env: Env,
    keys: jax.Array,
    max_steps: int,
    cfg: ExpertConfig = ExpertConfig(),
    conditions: jax.Array | None = None,
    perturb_cfg: perturb.PerturbConfig = perturb.PerturbConfig(),
):
    """Runs the expert from `env.reset(keys)` for `max_steps` control steps in one jitted scan,
    under the perturbation protocol (`conditions` (N,) indices into `perturb.CONDITIONS`; default
    all clean; schedules from `perturb.schedule_keys(keys)`).

    Returns (success (N,) bool - the goal held at some step, steps_to_success (N,) int32 with
    max_steps where it never held, final EnvState, perturb.Events).
    """
    act = make_policy(env, cfg)
    pert = perturb.Perturber(env, perturb_cfg)
    n = env.nworld
    if conditions is None:
        conditions = jnp.zeros(n, jnp.int32)

    @jax.jit
    def run(keys, sched):
        def body(carry, _):
            state, es, ev, done, when = carry
            a, es = act(env.privileged(state), es)
            state, ev, _ = pert.step(state, sched, ev, a)
            ok = env.success(state)
            when = jnp.where(ok & ~done, state.t, when)
            return (state, es, ev, done | ok, when), None

        state = env.reset(keys)
        init = (state, init_state(n), pert.init_events(sched), jnp.zeros(n, bool), jnp.full(n, max_steps, jnp.int32))
        (state, _, ev, done, when), _ = jax.lax.scan(body, init, None, length=max_steps)
        return done, when, state, ev

    sched = pert.schedule(perturb.schedule_keys(keys), jnp.asarray(conditions))
    return run(keys, sched)
