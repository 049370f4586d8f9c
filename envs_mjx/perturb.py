"""The paper's perturbation protocol, seeded and deterministic, batched over worlds.

Conditions (`CONDITIONS`, in the paper's column order):

- `clean`: nothing.
- `action_noise`: zero-mean Gaussian noise (sigma 0.1) added to every normalized 7-D action before
  it is executed, then clipped to [-1, 1]. The executed action is returned, so datasets store what
  the robot actually did.
- `target_shift`: the target object (the goal predicate's first argument) is moved 0.1 m in XY
  once, at a seeded step after execution has begun.
- `goal_shift`: the goal receptacle (the object or fixture owning the goal region, e.g. the basket
  or the plate) is moved 0.1 m in XY once, at a seeded step; whatever rests in or on it moves too.
- `combined`: all three.

When the shifts happen (`PerturbConfig.timing`):

- `"window"` (the paper's, the default): at a control step drawn per world, uniform in
  `target_window` (the approach) and in `goal_window` (mostly while the object is carried).
- `"stage"`: by the episode's own progress, so that the time in an episode does not tell when a
  shift comes. The target shift fires at the first control step t >= target_window[0] at which the
  grip site has covered a share u_t of its XY distance d0 to the target at the episode's start
  (before its first step): ||eef_xy - target_xy|| <= (1 - u_t) * d0. The goal shift fires at the
  first step at which the target is lifted (more than `lift` above its height at the start) and has
  covered a share u_g of its XY distance d1 to the goal at lift-off (the first step it was lifted):
  ||target_xy - goal_xy|| <= (1 - u_g) * d1. u_t ~ U(target_progress), u_g ~ U(goal_progress) per
  world. Positions (`env.privileged`) are read after the step's physics, before its shifts
  (`stage_due`); d0, the rest height and d1 travel in `Events.progress`. A shift whose moment has
  not come by step `stage_cap` does not happen (it stays PENDING, as a drawn step past the
  episode's end does). `config_record` is the config as a results folder records it: the stage
  timing's settings only under it.

The schedule (`Schedule`) is a pytree drawn from one key per world (`draw_schedule`): which
perturbations are on, the step of each shift ("window"), the progress share of each ("stage",
drawn from a key of its own, so the other draws are the same under either timing), and the order
in which shift directions are tried. Directions are tried at the moment of the shift, from the
then-current scene: a candidate is taken when the moved footprint stays inside the workspace (the
table, or on the floor the area LIBERO's regions span) and clear of every other object and fixture
resting on the surface. If no direction is clear, or the target is held in the gripper at that
moment, the shift is skipped and `Events` says why. A target that does not rest on the arena
surface (on a cookie box, on the stove, in a drawer) is not shifted (SKIPPED_BLOCKED): no 0.1 m
move keeps it on its support. Shifted objects keep their height and orientation and start at rest.
Same key, same schedule; same schedule and same trajectory, same shift.

    pert = Perturber(env)
    sched = pert.schedule(keys, jnp.full(n, CONDITIONS.index("combined")))
    ev = pert.init_events(sched)
    state, ev, executed = pert.step(state, sched, ev, actions)   # replaces env.step
"""

from __future__ import annotations

import dataclasses
import enum

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_mjx.env import EnvState

CONDITIONS = ("clean", "action_noise", "target_shift", "goal_shift", "combined")
TIMINGS = ("window", "stage")  # `PerturbConfig.timing`
# `PerturbConfig` fields that only the "stage" timing reads (`config_record` leaves them out otherwise).
STAGE_FIELDS = ("timing", "target_progress", "goal_progress", "lift", "stage_cap")
_PROGRESS_KEY = 0x57A6E  # fold_in data of the key the progress shares are drawn from (apart from the other draws)
# (noise, target shift, goal shift) per condition
_FLAGS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], bool)


class Shift(enum.IntEnum):
    """Outcome of one scheduled shift (`Events.target` / `Events.goal`)."""

    OFF = 0  # not part of this condition
    PENDING = 1  # scheduled, its step (or its share of the stage) not reached yet
    APPLIED = 2
    SKIPPED_HELD = 3  # the target was in the gripper at the shift step
    SKIPPED_BLOCKED = 4  # no direction kept it on the surface and clear of other objects


@dataclasses.dataclass(frozen=True)
class PerturbConfig:
    action_sigma: float = 0.1  # std of the noise on normalized actions (the paper's N(0, 0.1))
    shift: float = 0.1  # m, XY displacement of target / goal (the paper's 0.1 m)
    # Control steps at which shifts happen, uniform in [lo, hi), both after execution has begun.
    # Target shifts fall in the approach (the expert starts closing on LIBERO-Object after ~11
    # steps, the stand-in policy later), goal shifts mostly while the object is carried.
    target_window: tuple[int, int] = (5, 20)
    goal_window: tuple[int, int] = (25, 60)
    directions: int = 16  # candidate directions, tried in a seeded order
    clearance: float = 0.01  # m of free space kept between footprints after a shift
    floor_margin: float = 0.10  # m around LIBERO's placement regions that counts as workspace on the floor
    table_margin: float = 0.05  # m kept from the table edge
    # When shifts happen (module docstring): "window", a drawn step in the windows above; "stage",
    # a drawn share of the reach / the carry. "stage" also reads target_window[0]: not before it.
    timing: str = "window"
    # "stage": share of the reach (grip site to target, XY) / of the carry (target to goal, XY)
    # covered when the shift fires, uniform in [lo, hi) per world; away from both ends of the stage.
    target_progress: tuple[float, float] = (0.2, 0.8)
    goal_progress: tuple[float, float] = (0.2, 0.8)
    # m above its height at the episode's start: the target is lifted, the carry has begun ("stage").
    # corrector.teacher.TeacherConfig.lift's value, not imported: envs_mjx does not depend on corrector.
    lift: float = 0.02
    # "stage": last control step a shift may fire at (10 s at 20 Hz; the window shifts all come before
    # step 60): a reach or carry not that far along by then has stalled, and its shift does not happen.
    stage_cap: int = 200

    def __post_init__(self):
        if self.timing not in TIMINGS:
            raise ValueError(f"PerturbConfig.timing={self.timing!r}; choose from {', '.join(TIMINGS)}")
        for name in ("target_progress", "goal_progress"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi <= 1.0:
                raise ValueError(
                    f"PerturbConfig.{name}={(lo, hi)}: expected shares 0 <= lo <= hi <= 1 of the stage's distance"
                )


@struct.dataclass
class Schedule:
    """Per-world perturbation schedule (shapes for N worlds)."""

    condition: jax.Array  # (N,) int32 index into CONDITIONS
    noise: jax.Array  # (N,) bool
    target_on: jax.Array  # (N,) bool
    goal_on: jax.Array  # (N,) bool
    target_step: jax.Array  # (N,) int32 control step of the target shift ("window" timing)
    goal_step: jax.Array  # (N,) int32
    target_frac: jax.Array  # (N,) share of the reach covered when the target shift fires ("stage" timing)
    goal_frac: jax.Array  # (N,) share of the carry covered when the goal shift fires ("stage" timing)
    angle0: jax.Array  # (N, 2) first candidate direction of (target, goal) shift [rad]
    key: jax.Array  # (N, 2) noise key, folded with the step


@struct.dataclass
class Progress:
    """Where each world's reach and carry began, what the "stage" timing measures progress from
    (shapes for N worlds; -1: not measured yet)."""

    reach0: jax.Array  # (N,) grip site's XY distance to the target at the episode's start [m]
    rest_z: jax.Array  # (N,) the target's height then [m]
    carry0: jax.Array  # (N,) the target's XY distance to the goal at lift-off [m]


@struct.dataclass
class Events:
    """What the perturbations did so far (shapes for N worlds); part of every episode record."""

    target: jax.Array  # (N,) int32 `Shift`
    target_at: jax.Array  # (N,) int32 step it was applied or skipped (-1: not yet)
    target_delta: jax.Array  # (N, 2) XY displacement applied [m]
    goal: jax.Array  # (N,) int32 `Shift`
    goal_at: jax.Array  # (N,) int32
    goal_delta: jax.Array  # (N, 2) [m]
    progress: Progress | None = None  # the "stage" timing's references (None under "window")

    def record(self, i: int) -> dict:
        """World i's events as plain Python, for episode records."""
        out = {}
        for name in ("target", "goal"):
            kind = Shift(int(getattr(self, name)[i]))
            entry = {"outcome": kind.name.lower()}
            if kind not in (Shift.OFF, Shift.PENDING):
                entry["step"] = int(getattr(self, f"{name}_at")[i])
            if kind == Shift.APPLIED:
                entry["delta_xy"] = [round(float(v), 5) for v in getattr(self, f"{name}_delta")[i]]
            out[f"{name}_shift"] = entry
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class ShiftGeometry:
    """What the shifts need of one task's scene (NumPy, static in jit), from the env
    (``env.shift_geometry(cfg)``). K movable objects, F fixtures, in the env's `Privileged` order."""

    task: str  # the task's name, for messages
    goal: str  # the goal as the task names it
    target: int  # the target's index among the movable objects
    goal_obj: int  # the goal receptacle's index if it is a movable object (basket, plate), else -1
    goal_fix: int  # its index among the fixtures if it is one that can move (a mocap body), else -1
    radius: np.ndarray  # (K + F,) footprint radius [m]
    half_z: np.ndarray  # (K,) half height of each object [m]
    surface_z: float  # height of the surface the objects rest on [m]
    bounds: tuple  # ((x_lo, y_lo), (x_hi, y_hi)) [m] a shifted footprint must stay inside
    obj_qpos: np.ndarray  # (K,) qpos address of each object's free joint
    obj_dof: np.ndarray  # (K,) its first dof address
    fix_mocap: np.ndarray  # (F,) mocap id of each fixture (-1: static)


def schedule_keys(reset_keys: jax.Array) -> jax.Array:
    """(N, 2) schedule keys from the episodes' reset keys: the schedule is a function of the seed
    alone, so every configuration and condition of a seed shares shift steps and directions."""
    return jax.vmap(lambda k: jax.random.fold_in(k, 0x5EED))(reset_keys)


def draw_schedule(cfg: PerturbConfig, keys: jax.Array, condition: jax.Array, can_shift_goal: bool = True) -> Schedule:
    """keys (N, 2), condition (N,) int -> Schedule; `can_shift_goal`: the task has a goal
    receptacle the protocol can move (else goal_on is False everywhere)."""
    flags = jnp.asarray(_FLAGS)[condition]
    c = cfg

    def one(key):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        ts = jax.random.randint(k1, (), *c.target_window)
        gs = jax.random.randint(k2, (), *c.goal_window)
        # The progress shares from a key of their own, so the draws above keep their values.
        kt, kg = jax.random.split(jax.random.fold_in(key, _PROGRESS_KEY))
        ft = jax.random.uniform(kt, (), minval=c.target_progress[0], maxval=c.target_progress[1])
        fg = jax.random.uniform(kg, (), minval=c.goal_progress[0], maxval=c.goal_progress[1])
        return ts, gs, jax.random.uniform(k3, (2,), maxval=2 * jnp.pi), k4, ft, fg

    ts, gs, a0, nk, ft, fg = jax.vmap(one)(keys)
    return Schedule(
        condition=condition.astype(jnp.int32),
        noise=flags[:, 0],
        target_on=flags[:, 1],
        goal_on=flags[:, 2] & can_shift_goal,
        target_step=ts.astype(jnp.int32),
        goal_step=gs.astype(jnp.int32),
        target_frac=ft,
        goal_frac=fg,
        angle0=a0,
        key=nk,
    )


def config_record(cfg: PerturbConfig) -> dict:
    """``cfg`` as a results folder's protocol records it: the "stage" timing's settings
    (`STAGE_FIELDS`) only under that timing, so a "window" protocol reads as one recorded before
    the timing option existed (and such folders still resume)."""
    out = dataclasses.asdict(cfg)
    if cfg.timing == "window":
        for k in STAGE_FIELDS:
            del out[k]
    return out


def progress_reached(dist: jax.Array, start: jax.Array, frac: jax.Array) -> jax.Array:
    """(N,) bool: a distance that was ``start`` (N,) [m] when its stage began and is ``dist`` (N,)
    [m] now has had a share ``frac`` (N,) of it covered: dist <= (1 - frac) * start. A negative
    ``start`` (stage not begun) is never reached."""
    return (start >= 0) & (dist <= (1.0 - frac) * start)


def begin_reach(prog: Progress, eef_pos: jax.Array, target_pos: jax.Array) -> Progress:
    """``prog`` with the reach's start measured where it is not yet (reach0 < 0): grip site and
    target positions (N, 3) [m] -> their XY distance, and the target's height as its rest height."""
    new = prog.reach0 < 0
    d = jnp.linalg.norm(eef_pos[:, :2] - target_pos[:, :2], axis=-1).astype(prog.reach0.dtype)
    return prog.replace(
        reach0=jnp.where(new, d, prog.reach0),
        rest_z=jnp.where(new, target_pos[:, 2].astype(prog.rest_z.dtype), prog.rest_z),
    )


def stage_due(
    cfg: PerturbConfig,
    prog: Progress,
    t: jax.Array,
    eef_pos: jax.Array,
    target_pos: jax.Array,
    goal_pos: jax.Array,
    target_frac: jax.Array,
    goal_frac: jax.Array,
) -> tuple[jax.Array, jax.Array, Progress]:
    """The "stage" timing's firing rule at control step t (N,), from the grip site, the target and
    the goal (N, 3) [m] and each world's drawn shares (N,) (module docstring):

    - target: t >= target_window[0], and the reach covered target_frac of reach0;
    - goal: the target lifted (z > rest_z + lift), and the carry covered goal_frac of carry0, its
      XY distance to the goal at the first step it was lifted (recorded here);
    - neither after step ``stage_cap``.

    Returns (target due (N,) bool, goal due (N,) bool, ``prog`` with lift-off recorded). Whether a
    shift is still pending is the caller's to check."""
    lifted = (prog.reach0 >= 0) & (target_pos[:, 2] > prog.rest_z + cfg.lift)
    to_goal = jnp.linalg.norm(target_pos[:, :2] - goal_pos[:, :2], axis=-1).astype(prog.carry0.dtype)
    carry0 = jnp.where(lifted & (prog.carry0 < 0), to_goal, prog.carry0)
    reach = jnp.linalg.norm(eef_pos[:, :2] - target_pos[:, :2], axis=-1)
    open_ = t <= cfg.stage_cap
    due_t = open_ & (t >= cfg.target_window[0]) & progress_reached(reach, prog.reach0, target_frac)
    due_g = open_ & lifted & progress_reached(to_goal, carry0, goal_frac)
    return due_t, due_g, prog.replace(carry0=carry0)


def parse_conditions(text: str) -> list[str]:
    """ "clean,combined" or "all" -> condition names, validated."""
    names = list(CONDITIONS) if text == "all" else [c.strip() for c in text.split(",") if c.strip()]
    if not names:
        raise ValueError("no condition given; pass e.g. clean, combined or all")
    for c in names:
        condition_index(c)
    return names


def outcome_counts(outcomes) -> dict:
    """Counts of `Shift` outcomes (N,) by name, leaving out OFF."""
    outcomes = np.asarray(outcomes)
    return {Shift(v).name.lower(): int((outcomes == v).sum()) for v in np.unique(outcomes) if v != Shift.OFF}


def shifts_goal(name: str) -> bool:
    """Whether condition `name` moves the goal receptacle (ValueError for an unknown one)."""
    return bool(_FLAGS[condition_index(name)][2])


def condition_index(name: str) -> int:
    if name not in CONDITIONS:
        raise ValueError(f"unknown perturbation condition {name!r}; choose from {', '.join(CONDITIONS)}")
    return CONDITIONS.index(name)


class Perturber:
    """The protocol for one task's `Env`. Methods are jitted and batched over the env's worlds."""

    def __init__(self, env, cfg: PerturbConfig = PerturbConfig()):
        self.env, self.cfg = env, cfg
        g = env.shift_geometry(cfg)
        self.geo = g
        self.target, self.goal_obj, self.goal_fix = g.target, g.goal_obj, g.goal_fix
        self.radius, self.half_z, self.bounds = g.radius, g.half_z, g.bounds
        self.schedule = jax.jit(self._schedule)
        self.step = jax.jit(self._step)

    @property
    def can_shift_goal(self) -> bool:
        return self.goal_obj >= 0 or self.goal_fix >= 0

    def _schedule(self, keys: jax.Array, condition: jax.Array) -> Schedule:
        """keys (N, 2), condition (N,) int -> Schedule (`draw_schedule`)."""
        return draw_schedule(self.cfg, keys, condition, self.can_shift_goal)

    def check(self, conditions) -> None:
        """Raises ValueError for conditions this task cannot run (host side, before a run)."""
        for name in conditions:
            if shifts_goal(name) and not self.can_shift_goal:
                raise ValueError(
                    f"{self.geo.task}: goal {self.geo.goal!r} has no receptacle the protocol can move (an "
                    f"arena region, or a fixture the scene holds static), so {name!r} cannot shift it; use "
                    "a condition without goal_shift for this task"
                )

    def init_events(self, sched: Schedule) -> Events:
        n = sched.condition.shape[0]
        pend = lambda on: jnp.where(on, Shift.PENDING, Shift.OFF).astype(jnp.int32)  # noqa: E731
        return Events(
            target=pend(sched.target_on),
            target_at=jnp.full(n, -1, jnp.int32),
            target_delta=jnp.zeros((n, 2)),
            goal=pend(sched.goal_on),
            goal_at=jnp.full(n, -1, jnp.int32),
            goal_delta=jnp.zeros((n, 2)),
            progress=(
                Progress(
                    reach0=jnp.full(n, -1.0, jnp.float32),
                    rest_z=jnp.zeros(n, jnp.float32),
                    carry0=jnp.full(n, -1.0, jnp.float32),
                )
                if self.cfg.timing == "stage"
                else None
            ),
        )

    def noisy(self, sched: Schedule, t: jax.Array, actions: jax.Array) -> jax.Array:
        """actions (N, 7) -> executed actions (N, 7): noise where the schedule says, clipped."""
        keys = jax.vmap(jax.random.fold_in)(sched.key, t)
        eps = jax.vmap(lambda k: jax.random.normal(k, (7,)))(keys) * self.cfg.action_sigma
        return jnp.clip(actions + jnp.where(sched.noise[:, None], eps, 0.0), -1.0, 1.0)

    def _step(self, state: EnvState, sched: Schedule, ev: Events, actions: jax.Array):
        """One control step under the protocol: (state, sched, events, actions (N, 7)) ->
        (state, events, executed actions (N, 7)). Shifts due at the new step are applied after
        physics, so the next observation already shows them."""
        executed = self.noisy(sched, state.t, actions)
        if self.cfg.timing == "stage":  # a world's reach is measured from the state before its first step
            if ev.progress is None:
                raise ValueError(
                    "events without progress references under timing='stage'; make them with this "
                    "Perturber's init_events"
                )
            priv = self.env.privileged(state)
            ev = ev.replace(progress=begin_reach(ev.progress, priv.eef_pos, priv.obj_pos[:, self.target]))
        state = self.env.step(state, executed)
        state, ev = self._shift(state, sched, ev)
        return state, ev, executed

    # --- shifts -----------------------------------------------------------------------------
    def _shift(self, state: EnvState, sched: Schedule, ev: Events):
        t = state.t
        if self.cfg.timing == "stage":
            p = self.env.privileged(state)
            at_t, at_g, prog = stage_due(
                self.cfg,
                ev.progress,
                t,
                p.eef_pos,
                p.obj_pos[:, self.target],
                p.goal_pos,
                sched.target_frac,
                sched.goal_frac,
            )
            ev = ev.replace(progress=prog)
        else:
            at_t, at_g = t >= sched.target_step, t >= sched.goal_step
        due_t = (ev.target == Shift.PENDING) & at_t
        due_g = (ev.goal == Shift.PENDING) & at_g

        def apply(state_ev):
            st, e = state_ev
            priv = self.env.privileged(st)
            d = st.data
            k = len(self.half_z)
            # Target.
            held = priv.touching[:, self.target, -2] & priv.touching[:, self.target, -1]
            delta_t, ok_t = self._direction(priv, self.target, -1, sched.angle0[:, 0], carried=None)
            ok_t = ok_t & ~self._off_surface_all(priv)[:, self.target]  # no 0.1 m move keeps it on a box / in a drawer
            do_t = due_t & ~held & ok_t
            outcome_t = jnp.where(held, Shift.SKIPPED_HELD, jnp.where(ok_t, Shift.APPLIED, Shift.SKIPPED_BLOCKED))
            qpos, qvel = d.qpos, d.qvel
            qpos, qvel = self._move_object(qpos, qvel, self.target, delta_t, do_t)
            e = e.replace(
                target=jnp.where(due_t, outcome_t, e.target).astype(jnp.int32),
                target_at=jnp.where(due_t, t, e.target_at),
                target_delta=jnp.where(do_t[:, None], delta_t, e.target_delta),
            )
            # Goal receptacle and what rests on it.
            mocap_pos = d.mocap_pos
            if self.can_shift_goal:
                gi = self.goal_obj if self.goal_obj >= 0 else k + self.goal_fix
                # Objects resting in or on the receptacle move with it; one held in the gripper does not.
                riders = priv.touching[:, :k, gi] & (
                    priv.obj_pos[:, :, 2] > _owner_z(priv, self.goal_obj, self.goal_fix)[:, None]
                )
                riders = riders & ~(priv.touching[:, :k, -2] & priv.touching[:, :k, -1])
                delta_g, ok_g = self._direction(priv, self.goal_obj, self.goal_fix, sched.angle0[:, 1], carried=riders)
                do_g = due_g & ok_g
                for j in range(k):
                    move = do_g & ((j == self.goal_obj) | riders[:, j])
                    qpos, qvel = self._move_object(qpos, qvel, j, delta_g, move)
                if self.goal_fix >= 0:
                    mid = int(self.geo.fix_mocap[self.goal_fix])
                    step = jnp.where(do_g[:, None], jnp.pad(delta_g, ((0, 0), (0, 1))), 0.0)
                    mocap_pos = mocap_pos.at[:, mid].add(step)
                outcome_g = jnp.where(ok_g, Shift.APPLIED, Shift.SKIPPED_BLOCKED)
                e = e.replace(
                    goal=jnp.where(due_g, outcome_g, e.goal).astype(jnp.int32),
                    goal_at=jnp.where(due_g, t, e.goal_at),
                    goal_delta=jnp.where(do_g[:, None], delta_g, e.goal_delta),
                )
            # Positions, contacts, sensors and observations recomputed: the next observation sees the shift.
            return self.env.set_data(st, d.replace(qpos=qpos, qvel=qvel, mocap_pos=mocap_pos)), e

        return jax.lax.cond(jnp.any(due_t | due_g), apply, lambda s: s, (state, ev))

    def _move_object(self, qpos, qvel, j, delta, mask):
        """Moves movable object j by delta (N, 2) [m] in XY where mask (N,), at rest."""
        adr, dof = int(self.geo.obj_qpos[j]), int(self.geo.obj_dof[j])
        pos = qpos[:, adr : adr + 2]
        qpos = qpos.at[:, adr : adr + 2].set(jnp.where(mask[:, None], pos + delta, pos))
        vel = qvel[:, dof : dof + 6]
        qvel = qvel.at[:, dof : dof + 6].set(jnp.where(mask[:, None], 0.0, vel))
        return qpos, qvel

    def _off_surface_all(self, priv):
        """(N, K) bool: objects not resting on the arena surface (stacked, in a fixture, lifted)."""
        return priv.obj_pos[:, :, 2] > self.geo.surface_z + jnp.asarray(self.half_z) + 0.02

    def _direction(self, priv, obj, fix, angle0, carried):
        """First clear direction for moving object `obj` (or fixture `fix`) by cfg.shift;
        `carried` (N, K) bool marks objects that move along (they do not block), or None.

        Returns (delta (N, 2) [m], found (N,) bool)."""
        c, k = self.cfg, len(self.half_z)
        n_dir = c.directions
        angles = angle0[:, None] + 2 * jnp.pi * jnp.arange(n_dir) / n_dir  # (N, D)
        cand = c.shift * jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)  # (N, D, 2)
        me = obj if obj >= 0 else k + fix
        centre = priv.obj_pos[:, obj, :2] if obj >= 0 else priv.fixture_pos[:, fix, :2]
        new = centre[:, None, :] + cand  # (N, D, 2)
        r = self.radius[me]
        lo, hi = self.bounds
        inside = jnp.all((new - r >= jnp.asarray(lo)) & (new + r <= jnp.asarray(hi)), axis=-1)
        # Obstacles: other objects resting on the surface (lifted or held ones do not block), and
        # fixtures other than the one moved.
        others_xy = jnp.concatenate([priv.obj_pos[:, :, :2], priv.fixture_pos[:, :, :2]], axis=1)  # (N, K+F, 2)
        nf = priv.fixture_pos.shape[1]
        on_surface = jnp.concatenate(
            [~self._off_surface_all(priv), jnp.ones((priv.obj_pos.shape[0], nf), bool)], axis=1
        )
        block = on_surface & (jnp.arange(k + nf) != me)
        if carried is not None:
            block = block & ~jnp.pad(carried, ((0, 0), (0, nf)))
        gap = jnp.linalg.norm(new[:, :, None, :] - others_xy[:, None, :, :], axis=-1)  # (N, D, K+F)
        clear = jnp.all((gap >= r + jnp.asarray(self.radius) + c.clearance) | ~block[:, None, :], axis=-1)
        ok = inside & clear
        first = jnp.argmax(ok, axis=1)
        found = jnp.any(ok, axis=1)
        return jnp.take_along_axis(cand, first[:, None, None], axis=1)[:, 0], found


def _owner_z(priv, obj, fix):
    return priv.obj_pos[:, obj, 2] if obj >= 0 else priv.fixture_pos[:, fix, 2]


def primitive_geometry(env, cfg: PerturbConfig) -> ShiftGeometry:
    """:class:`ShiftGeometry` of an ``envs_mjx.env.Env`` (the primitive scenes)."""
    sc, tb = env.scene, env.tables
    owner = sc.goal_owner
    infos = sc.infos
    return ShiftGeometry(
        task=sc.task.name,
        goal=sc.goal,
        target=sc.movable.index(sc.target),
        # A movable receptacle (basket, plate) or a fixture (cabinet, stove); neither for an arena region.
        goal_obj=sc.movable.index(owner) if owner in sc.movable else -1,
        goal_fix=sc.fixtures.index(owner) if owner in sc.fixtures else -1,
        radius=np.array([infos[n].radius for n in sc.movable] + [infos[n].radius for n in sc.fixtures]),
        half_z=np.array([infos[n].half_extents[2] for n in sc.movable]),
        surface_z=float(sc.layout.surface_z),
        bounds=_workspace(sc, cfg),
        obj_qpos=np.asarray(tb.obj_qpos, np.int64),
        obj_dof=np.asarray([int(d[0]) for d in tb.obj_dof], np.int64),
        fix_mocap=np.asarray(tb.fix_mocap, np.int64).reshape(-1),
    )


def _workspace(scene, cfg: PerturbConfig):
    """((x_lo, y_lo), (x_hi, y_hi)) [m] a shifted footprint must stay inside."""
    if scene.layout.table:
        from envs_mjx.scene import TABLE_HALF

        hx, hy = TABLE_HALF[0] - cfg.table_margin, TABLE_HALF[1] - cfg.table_margin
        return (-hx, -hy), (hx, hy)
    lo = np.array([np.inf, np.inf])
    hi = -lo
    for p in scene.plan:
        if p.kind == "region":
            r = scene.infos[p.name].radius
            lo = np.minimum(lo, np.array(p.lo) - r)
            hi = np.maximum(hi, np.array(p.hi) + r)
    return tuple(lo - cfg.floor_margin), tuple(hi + cfg.floor_margin)
