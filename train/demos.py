"""Demonstrations for the learned prompt-following policy (`train.policy`): the privileged expert on
LIBERO's scenes, streamed through a batch of worlds, with DART noise and recovery segments.

    python -m train.demos --suite libero_object --out data/demos/object
        [--tasks 0,3] [--init-states 0:50] [--repeats 1] [--placements libero] [--worlds 64]
        [--dart 0.1] [--recovery-fraction 0.3] [--kinds target_shift,grasp_shift,drop,goal_shift]
        [--seed 0] [--max-steps N] [--keep-failed] [--flush-seconds S] [--compression gzip|lzf|none]
        [--directive-span budget|stage] [--counterfactual 0.0] [--look-again]

then `python -m train.policy --suite libero_object --data data/demos/object --out runs/policy_object`.

Episodes. Episode e of task T starts from LIBERO's initial state e mod 50 as `LiberoEnv.reset` sets
it (its fixture poses, openpi's 10 wait steps); `--init-states A:B` picks the states, `--repeats R`
runs each R times (episode i + 50 r: the same state, other noise and perturbation draws);
`--placements sampled` starts from seeded placements as LIBERO's samplers draw them instead
(`LiberoEnv(init_states="sampled")`: --init-states indexes those, 0..999, and repeats add 1000);
`--placements mixed` from both (`init_states="mixed"`: 0..49 LIBERO's states, 50..1049 the
placements, repeats add 1050). The demos' `init_state` is the row of that table. LIBERO's placement
regions are a few centimetres wide, so seeded placements lie close to one of the 50 states: the
perturbations are what put a target or a goal elsewhere (a 10 cm shift), and `--kinds` weighs them.
One device: `LiberoEnv` renders on one (run several processes on disjoint --tasks, one --out each,
for several GPUs). The expert
(`libero_expert.make_policy`) acts on ground truth every step; an episode ends at the step LIBERO's
goal first holds, or at the step cap (openpi's, `LiberoEnv.max_steps`; a recovery episode gets
`DemoConfig.horizon` more for its detour; `--max-steps` sets one cap for all). Only episodes that
succeed are written (`--keep-failed` writes the others too, marked `success` False: for
inspection); the summary counts the rest.

A task's episodes (`plan`: the initial states, once per repeat) stream through one batch of
`--worlds` worlds (`run_stream`): a world whose episode ended takes the task's next one, its env,
expert, teacher and perturbation state, noise key and step count started afresh (the batch's
`env.reset`, the refilled worlds picked from it by mask) while the other worlds run on. A refill
resets the whole batch, so it waits until `REFILL_AT` of the worlds are idle (or the episodes left
fit); worlds with none left hold still, unrecorded, until the task's last episode ends. An
episode's draws, noise (keyed by its own step) and perturbation timing are its own, so its
content is a function of (seed, task, episode), whichever world and step it starts at, up to
MJX-Warp's batch-dependent float32 rounding (~1e-6 per step), which can part a borderline episode
(and a shift applied in another world at the same step: perturb's forward of every world
recomputes that step's observation in all of them).

DART noise (Laskey et al. 2017). The env executes clip(expert action + eps, -1, 1), eps ~ N(0,
sigma^2) on the six arm dimensions (`--dart` sigma in action units: x 0.05 m, x 0.5 rad per step),
drawn from a key per episode (`episode_keys`: seed, task, episode) folded with the step
(`dart_noise`), so the policy sees the off-nominal states the noise leads to. The gripper is not
noised: a flipped gripper command is a drop, which the `drop` perturbation makes on purpose and
labels. The label stored as the demo's `actions` is the expert's clean action at that state; what
the env executed is stored beside it (`executed_actions`).

Recovery episodes. A fraction `--recovery-fraction` of each task's episodes (the j-th of the
task's list when ((j + T) x golden ratio) mod 1 < F: evenly spread, the same for a rerun) get one
perturbation, of a kind drawn per episode from `--kinds` that the task allows (uniformly; `NAME:W`
weighs one W times: `--kinds target_shift:3,grasp_shift,drop,goal_shift`), at a moment drawn
per episode (a shift: a share of the reach or the carry, `DemoConfig.share`, as perturb's "stage"
timing measures them; a drop: a height):

- `target_shift`: perturb's target shift (0.1 m, a clear direction, not while held) while the
  expert's hand reaches for the target -> TARGET_MOVED, re-approach.
- `grasp_shift`: the same shift as the jaws begin to close on it (`DemoConfig.close_at` steps into
  the expert's CLOSE) -> EMPTY_GRASP (or TARGET_MOVED before the teacher saw the grasp), re-grasp.
- `drop`: the gripper forced open for `DemoConfig.drop_steps` steps once the lifted target is a
  drawn height above where it rested (`DemoConfig.drop_height`; a slid one, LIBERO-Goal's plate,
  that far along the table; the label stays the expert's: close) -> DROPPED, re-grasp and carry.
- `goal_shift`: perturb's goal shift of the receptacle during the carry -> GOAL_MOVED, re-place.

The shifts need a pick-and-place the perturbations run on (`LiberoEnv.shift_geometry`; the goal
shift a receptacle that can move); a chained task (a drawer opened first) takes `drop` only; an
articulation goal none (its episodes are all nominal).

Labels. The privileged rule teacher (`corrector.teacher.Teacher.for_env`) runs beside every step.
From the step after an observable failure event (any but TIMEOUT, which a timer raises: the expert
does nothing different after it) the observations are labelled with prompt
`prompts.recovery_prompt(instruction, RecoveryRecord(RECOVERY_STAGE[event], object, goal))` for
`DemoConfig.horizon` steps (100: `corrector.loop`'s recovery budget; the episode may end sooner, at
success), as the loop sends a directive: for its whole budget, whatever the stage, so the policy
learns to act on it through the re-approach and what follows (`--directive-span budget`). With
`--directive-span stage` the label ends once the teacher's stage passes that recovery stage
(re-approach: ALIGN reached; re-grasp: MOVE; re-carry after a drop: PLACE; re-place: SUCCESS);
the rest of a deployed directive's budget then falls on states the policy saw only under the bare
instruction. Every other step carries the bare instruction. Events in nominal episodes (a grasp
missed under the noise) are labelled the same way. `train.policy` keeps one prompt per demo, so an
episode is written as one demo per run of steps with one prompt (attrs `episode`, `segment`, `t0`
tie them together).

Counterfactual directives (`--counterfactual P`). With the labels above each kind of state comes
with one directive only, so nothing in the data ties an action to a directive's words: a policy
may read any directive as "recover" and take what to do from the images. With P > 0 each
observable event gets, with probability P (drawn per episode and step, `counter_directive`), the
other side's directive, and the expert does what it says (`Generator._follow`): after a target
shift or an empty grasp (pick side: re-approach, re-grasp) it is told to find the goal and place
the object there, and carries, lowers and releases at the goal whatever it holds
(`libero_expert.pretend_held`) before it takes the task up again; after a drop, a goal shift or a
misplacement (carry side: carry it to the goal, re-place) it is told one of the pick side's (reach
the object again, line up with it, re-grasp it) and starts the pick over, opening the gripper on
what it carries. The segment is labelled with that directive for the budget as any other (attr
`commanded` True); an event while the place goes on keeps it. Tasks without a pick-and-place that
is no slide (`Generator.can_command`) get none.

Looking again (`--look-again`). A target shifted toward the robot leaves the wrist camera's view
from the hand's reach height (in LIBERO-Object it sits at the view's edge, a few pixels of the
agent view), and the privileged expert heads for it straight, which a policy that sees only the
images cannot copy. With the flag, after an event whose directive is the re-approach (find the
object again where it is now) the expert first rises, straight up with the gripper open, to the
height its hand started the episode at, from where the wrist view takes in the table around the
hand as at the start, and re-approaches from there (`Generator._look`).

Layout (`train.policy.write_demos`: one HDF5 shard each time `--worlds` episodes of a task have
ended, and one for its rest, written atomically, then the manifest; `--flush-seconds S` also
writes one of the episodes ended so far at the first to end S seconds after the last shard, so a
job cut by a time limit keeps what it made; which shard holds an episode does not change the
episode):

    <out>/manifest.json  {"format", "suite", "generator": {settings}, "shards": {"task03_part0000.hdf5":
                          {"demos", "steps", "task", "episodes", "success", "kept", "episode_steps", "kinds",
                           "outcomes", "events", "recovery_segments", "recovery_steps", "seconds"}}}
      data/demo_<i>/ attrs: prompt, task, task_name, episode, init_state, seed, dart, kind, outcome,
                            success, episode_steps, segment, t0, failure, recovery_stage
        obs/agentview_rgb, obs/eye_in_hand_rgb (T, S, S, 3) uint8: as env.observe(images="policy"),
                            S = --image-size: 112 (default) pooled to the policy's working resolution
                            on the device (`bc.pooled_views`), 224 as sent
        obs/state (T, 8) float32   actions (T, 7) float32: the expert's clean labels
        executed_actions (T, 7) float32   labels/stage (T,) int8, labels/failure (T,) int8: the
        teacher's stage and event after each step's action   labels/t (T,) int32: step in the episode

A shard holds the next `--worlds` episodes to end (or fewer, flushed), its entry lists them in the task's order
(`seconds`: the stream's time since the task's previous shard). Images are gzip-compressed one
frame per chunk by default (write_demos): at 224 px ~171 KB per step for both views (of 301 KB raw;
LIBERO-Object task 0: the floor's wood texture leaves gzip little to take), at 112 px a quarter of
that. `--compression lzf` (h5py's filter) or `none` (contiguous, the raw size) write and read
faster: for a GPU job whose disk holds the data (a suite's 8 GB of gzip shards read in ~150 s).

Resume. A rerun of the same command reads the manifest and streams only the episodes of each task
that no shard of it lists, numbering its shards on from the task's last: no name is reused and no
episode written twice, and a killed run loses only the episodes in flight and those ended since
its last shard. A folder made with other settings is refused. Prints one JSON line last:
episodes, kept, failed, steps, recovery segments per stage, bytes and bytes per step over the
folder; `written`, the episodes this run streamed, `skipped`, those the folder held already;
seconds of this run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from tqdm import tqdm

from corrector import prompts, teacher
from corrector.policy import bc
from corrector.stages import Stage
from corrector.teacher import Failure, observable_events
from envs_mjx import cli, expert, libero_data, libero_env, libero_expert, perturb, replay, robot, suites, warp_graphs
from envs_mjx.env import select_worlds
from train.policy import COMPRESSIONS, FORMAT, MANIFEST, Demo, write_demos

KINDS = ("nominal", "target_shift", "grasp_shift", "drop", "goal_shift")
NOMINAL, TARGET_SHIFT, GRASP_SHIFT, DROP, GOAL_SHIFT = range(len(KINDS))
SPANS = ("budget", "stage")  # DemoConfig.directive_span
GOLDEN = 0.6180339887  # low-discrepancy sequence: which of a task's episodes get a perturbation
NEVER = 2**30  # a perturb schedule step that never comes
# Directives by what they ask of the hand (`counter_directive`): the pick side's (reach the object
# again, line up with it, re-grasp it) start the pick over; the carry side's (carry it to the goal,
# place it there) finish the place.
PICK_SIDE = (Stage.APPROACH, Stage.ALIGN, Stage.GRASP)
CARRY_SIDE = (Stage.MOVE, Stage.PLACE)
COUNTER_SALT = 0xC0F  # folded into an episode's key (and the step) for its counterfactual draws
LOOK_TOL = 0.02  # m: the look-again rise is over this close to the start height (the expert's 2 x reach_tol)
# perturb's condition of each of KINDS: the shifts are perturb's, the drop is this module's own
CONDITIONS = ("clean", "target_shift", "target_shift", "clean", "goal_shift")
# Share of the worlds idle that makes a refill. A refill resets the whole batch (openpi's 10 wait
# steps of every world, unrendered: about R = 2 of its env steps); waiting for k of N worlds idles
# about k / 2 per step. The sum is least at k / N = sqrt(2 R / L) for episodes of L ~ 150 steps.
REFILL_AT = 0.15
GENERATOR = "train.demos"
IMAGE_SIZES = (bc.IMAGE_SHAPE[0], bc.IMAGE_SHAPE[0] // bc.BCConfig().pool)  # 224 as sent, 112 working
_GENERATORS: dict = {}  # the compiled task being generated, reused by a rerun


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """What the demonstrations depend on (all of it recorded in the manifest)."""

    suite: str = "libero_object"
    tasks: tuple[int, ...] = ()
    inits: tuple[int, ...] = tuple(range(50))  # rows of the placements' table (libero_env.table_size)
    repeats: int = 1  # episodes per initial state (other noise and perturbation draws)
    placements: str = "libero"  # "libero": LIBERO's initial states; "sampled": seeded placements; "mixed": both
    worlds: int = 64  # worlds in flight; episodes per shard
    image_size: int = 112  # stored views [px]: 224 as sent, or the policy's working resolution
    dart: float = 0.1  # sigma of the arm noise [action units]; the protocol's action noise is 0.1
    recovery_fraction: float = 0.3
    kinds: tuple[str, ...] = KINDS[1:]  # perturbations a recovery episode draws from, uniformly (a repeat: weight)
    seed: int = 0
    max_steps: int | None = None  # None: openpi's cap (+ horizon for recovery episodes)
    keep_failed: bool = False
    horizon: int = 100  # steps at most labelled after an event: corrector.loop.LoopConfig.recovery_budget
    # how long a directive labels the steps after an event (`segments`): "budget", the horizon (or the
    # episode's end), as the loop sends it; "stage", until the teacher's stage passes its recovery stage
    directive_span: str = "budget"
    drop_steps: int = 8  # gripper forced open [steps]: the gripper's full swing takes 8
    share: tuple[float, float] = (0.2, 0.8)  # share of the reach / carry covered when a shift fires
    # drop: the target this high above its resting height in the hand (a slid one: this far along the
    # table) [m]; low drops land upright and are taken again, high ones may tip over (the expert
    # re-grasps what it can; the rest is not kept)
    drop_height: tuple[float, float] = (0.03, 0.10)
    close_at: tuple[int, int] = (1, 3)  # grasp_shift: steps into the expert's CLOSE, [lo, hi)
    # share of observable events whose directive is the other side's (`counter_directive`), which
    # the expert then follows: what ties an action to the directive's words
    counterfactual: float = 0.0
    # after a re-approach directive the expert first rises to the height its hand started the episode
    # at (`Generator._look`), where the wrist camera sees the table around it again
    look_again: bool = False

    def record(self) -> dict:
        """The settings as the manifest stores them (JSON types)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


# ---- per-episode draws ---------------------------------------------------------------------------


def episode_keys(seed: int, task: int, episodes) -> np.ndarray:
    """(N, 2) uint32 PRNG keys, one per episode: fold_in(fold_in(PRNGKey(seed), task), episode)."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), task)
    return np.asarray(jax.vmap(lambda e: jax.random.fold_in(base, e))(jnp.asarray(episodes, jnp.uint32)))


def dart_noise(keys, t, sigma):
    """keys (N, 2) (`episode_keys`), t (N,) int step, sigma [action units] -> (N, 7) float32:
    N(0, sigma^2) on the six arm dimensions, 0 on the gripper."""
    eps = jax.vmap(lambda k, s: jax.random.normal(jax.random.fold_in(k, s), (6,)))(keys, t)
    return jnp.pad(eps * sigma, ((0, 0), (0, 1))).astype(jnp.float32)


def counter_directive(keys, t, recovery, fired, p):
    """Which of this step's observable events (`fired` (N,) bool, their recovery stages `recovery`
    (N,)) get the other side's directive instead of their own, with probability `p` each, drawn
    from the episode's key (N, 2) folded with its step t (N,) and COUNTER_SALT: a pick-side stage
    gets PLACE's (find the goal and place the object there), a carry-side one one of PICK_SIDE's,
    drawn uniformly; UNKNOWN_FAILURE's names no side and keeps its own. -> (commanded (N,) bool,
    the directive's stage (N,) int32: `recovery` where not commanded)."""
    pick = jnp.isin(recovery, jnp.asarray(PICK_SIDE, jnp.int32))
    carry = jnp.isin(recovery, jnp.asarray(CARRY_SIDE, jnp.int32))

    def one(key, step):
        return jax.random.uniform(jax.random.fold_in(jax.random.fold_in(key, step), COUNTER_SALT), (2,))

    u = jax.vmap(one)(keys, t)
    commanded = fired & (pick | carry) & (u[:, 0] < p)
    which = (u[:, 1] * len(PICK_SIDE)).astype(jnp.int32)  # u in [0, 1)
    other = jnp.asarray(PICK_SIDE, jnp.int32)[which]
    stage = jnp.where(pick, jnp.int32(Stage.PLACE), other)
    return commanded, jnp.where(commanded, stage, recovery).astype(jnp.int32)


class Draws(NamedTuple):
    """One batch's per-episode draws (host arrays, N episodes)."""

    kind: np.ndarray  # (N,) int32 index into KINDS
    share: np.ndarray  # (N,) float32
    close_at: np.ndarray  # (N,) int32
    height: np.ndarray  # (N,) float32 [m]


@struct.dataclass
class Triggers:
    """Each world's perturbation and where it stands (shapes for N worlds)."""

    kind: jax.Array  # (N,) int32 index into KINDS
    share: jax.Array  # (N,) float32 share of the reach / carry at which it fires
    close_at: jax.Array  # (N,) int32 grasp_shift: steps into the expert's CLOSE
    height: jax.Array  # (N,) drop: the target's rise (a slide: travel) from rest at which the gripper opens [m]
    rest: jax.Array  # (N, 3) the target's position at the episode's start [m]
    reach0: jax.Array  # (N,) grip site's XY distance to the target at the episode's start [m]
    carry0: jax.Array  # (N,) the target's XY distance to the goal when the carry began [m] (-1: not yet)
    fired_at: jax.Array  # (N,) int32 step the perturbation fired (-1: not yet)
    open_left: jax.Array  # (N,) int32 steps the gripper stays forced open
    placing: jax.Array  # (N,) bool the expert follows a counterfactual place directive (`counter_directive`)
    looking: jax.Array  # (N,) bool the expert rises to look again (`Generator._look`)
    look_z: jax.Array  # (N,) the grip site's height at the episode's start [m]


def draw(cfg: DemoConfig, task: int, positions, episodes, allowed: tuple[str, ...]) -> Draws:
    """Which episodes get a perturbation (by their position j in the task's list: ((j + task) x
    GOLDEN) mod 1 < recovery_fraction), of which kind (uniform over `allowed`) and when, from a
    generator seeded (seed, task, episode): the same episode draws the same in any batch."""
    kind, share, close_at, height = [], [], [], []
    for j, e in zip(positions, episodes):
        rng = np.random.default_rng([cfg.seed, task, int(e)])
        k = rng.integers(len(allowed)) if allowed else 0
        pick = bool(allowed) and ((j + task) * GOLDEN) % 1.0 < cfg.recovery_fraction
        kind.append(KINDS.index(allowed[k]) if pick else NOMINAL)
        share.append(rng.uniform(*cfg.share))
        close_at.append(rng.integers(*cfg.close_at))
        height.append(rng.uniform(*cfg.drop_height))
    return Draws(
        np.asarray(kind, np.int32),
        np.asarray(share, np.float32),
        np.asarray(close_at, np.int32),
        np.asarray(height, np.float32),
    )


# ---- labels --------------------------------------------------------------------------------------


class Segment(NamedTuple):
    """Steps [start, stop) of an episode with one prompt."""

    start: int
    stop: int
    stage: int  # corrector.stages.Stage of the directive; -1: the bare instruction
    failure: int  # corrector.teacher.Failure of the event that opened it; 0: none


def segments(failure, stage, recovery, horizon: int, span: str = "budget") -> list[Segment]:
    """An episode's prompt runs from the teacher's outputs (T,) after each step's action (row t:
    after action t, so an event there labels observations t + 1 on): a segment opens at an
    observable event (`teacher.observable_events`) with its recovery stage and closes after
    `horizon` steps (the episode ends at SUCCESS), as `corrector.loop` sends a directive for its
    recovery budget whatever the stage; with `span="stage"` also once the teacher's stage passes its
    recovery stage (or reaches SUCCESS). A new event reopens it with its own stage. Consecutive
    steps with the same prompt form one segment."""
    if span not in SPANS:
        raise ValueError(f"directive span {span!r}; expected one of {', '.join(SPANS)}")
    failure, stage, recovery = (np.asarray(x) for x in (failure, stage, recovery))
    seen = observable_events(failure)
    n = len(failure)
    label = np.full(n, -1, np.int64)
    cause = np.zeros(n, np.int64)
    cur, why, since = -1, 0, 0
    for t in range(1, n):
        k = t - 1
        if seen[k]:
            cur, why, since = int(recovery[k]), int(failure[k]), t
        elif cur >= 0 and (t - since >= horizon or (span == "stage" and (stage[k] > cur or stage[k] == Stage.SUCCESS))):
            cur, why = -1, 0
        label[t], cause[t] = cur, why
    out: list[Segment] = []
    start = 0
    for t in range(1, n + 1):
        if t == n or label[t] != label[start]:
            out.append(Segment(start, t, int(label[start]), int(cause[start])))
            start = t
    return out


# ---- the generator -------------------------------------------------------------------------------


class Generator:
    """One task's compiled env (`nworld` worlds), expert, rule teacher and perturbations, the
    jitted step of all of them (`tick`) and the start of episodes in some worlds (`begin`, `pick`)."""

    def __init__(self, suite: str, task: int, nworld: int, placements: str, cfg: DemoConfig):
        self.cfg = cfg
        self.env = env = libero_env.LiberoEnv(suite, task, nworld, init_states=placements)
        tables, self.task = env.expert_view
        self.act = libero_expert.make_policy(tables, self.task)
        self.teacher = teacher.Teacher.for_env(env)
        self.target = self.task.consts.target
        skill = self.task.skill
        # The expert's pick-and-place phase is its phase less this (a chained task's skill comes first).
        self.place_offset = libero_expert.CHAIN_PHASE if self.task.chained else 0
        self.pert = perturb.Perturber(env) if skill is None else None
        if skill is None:
            allowed = ["target_shift", "grasp_shift", "drop"] + (["goal_shift"] if self.pert.can_shift_goal else [])
        else:
            allowed = ["drop"] if self.task.chained else []
        self.allowed = tuple(k for k in KINDS if k in allowed)
        self.object, self.goal = prompts.context_names(env.scene)
        # Counterfactual directives need a pick-and-place the expert can be told to redo either side
        # of (a slide's or an articulation's phases differ).
        self.can_command = self.pert is not None and self.task.slide is None
        # The env and expert states are donated, as libero_expert.rollout's: on a GPU, MJX-Warp replays
        # its captured graphs only on reused buffers. (The teacher's state shares buffers with the
        # privileged view it was made from, so neither is.)
        self.tick = jax.jit(self._tick, donate_argnums=(0, 1))
        self.begin = jax.jit(self._begin)
        # A refill: the refilled worlds' (carry, schedule) from `begin`'s, the others' kept. The old
        # ones are donated, so the result reuses their buffers (the graphs `tick` captured replay).
        self.pick = jax.jit(select_worlds, donate_argnums=(2,))
        # The views as stored: pooled to the policy's working resolution on the device (before the
        # copy to the host) where --image-size asks for it.
        factor = bc.IMAGE_SHAPE[0] // cfg.image_size
        self.store = jax.jit(lambda v: bc.pooled_views(v, factor)) if factor > 1 else (lambda v: v)

    def kinds(self, wanted: tuple[str, ...]) -> tuple[str, ...]:
        """The perturbation kinds of `wanted` this task allows, each as often as `wanted` lists it
        (its weight)."""
        return tuple(k for k in self.allowed for _ in range(wanted.count(k)))

    def _begin(self, state, kind, share, close_at, height, keys):
        """The carry of worlds that start episodes from `state` (env.reset's), their draws (N,)
        (`Draws`' fields) and keys (N, 2) -> ((env state, expert state, teacher state, perturb
        events, triggers, privileged): what `tick` carries, perturb's schedule or None)."""
        n = kind.shape[0]
        priv = self.env.privileged(state)
        tgt = priv.obj_pos[:, self.target]
        trig = Triggers(
            kind=kind,
            share=share,
            close_at=close_at,
            height=height,
            rest=tgt.astype(jnp.float32),
            reach0=jnp.linalg.norm(priv.eef_pos[:, :2] - tgt[:, :2], axis=-1),
            carry0=jnp.full(n, -1.0, jnp.float32),
            fired_at=jnp.full(n, -1, jnp.int32),
            open_left=jnp.zeros(n, jnp.int32),
            placing=jnp.zeros(n, bool),
            looking=jnp.zeros(n, bool),
            look_z=priv.eef_pos[:, 2].astype(jnp.float32),
        )
        sched = ev = None
        if self.pert is not None:
            cond = jnp.asarray([perturb.condition_index(c) for c in CONDITIONS], jnp.int32)[kind]
            sched = self.pert.schedule(perturb.schedule_keys(keys), cond)
            ev = self.pert.init_events(sched)
        return (state, expert.init_state(n), self.teacher.init(priv), ev, trig, priv), sched

    def _due(self, trig: Triggers, es, priv, t, live):
        """(triggers, target shift due (N,), goal shift due (N,)) at the start of step t (N,); only
        worlds `live` (N,) bool fire."""
        place = es.phase - self.place_offset
        tgt = priv.obj_pos[:, self.target]
        reach = jnp.linalg.norm(priv.eef_pos[:, :2] - tgt[:, :2], axis=-1)
        carry = jnp.linalg.norm(tgt[:, :2] - priv.goal_pos[:, :2], axis=-1)
        moving = place == expert.Phase.MOVE
        held = (place == expert.Phase.LIFT) | moving
        if self.task.slide is None:  # lifted this high
            risen = tgt[:, 2] - trig.rest[:, 2] >= trig.height
        else:  # slid along the table this far (LIBERO-Goal's plate is never lifted)
            risen = jnp.linalg.norm(tgt[:, :2] - trig.rest[:, :2], axis=-1) >= trig.height
        carry0 = jnp.where(moving & (trig.carry0 < 0), carry, trig.carry0).astype(jnp.float32)
        free, kind = (trig.fired_at < 0) & live, trig.kind
        reached = (place == expert.Phase.APPROACH) & perturb.progress_reached(reach, trig.reach0, trig.share)
        carried = moving & perturb.progress_reached(carry, carry0, trig.share)
        closing = (place == expert.Phase.CLOSE) & (es.timer == trig.close_at)
        target = free & (((kind == TARGET_SHIFT) & reached) | ((kind == GRASP_SHIFT) & closing))
        goal = free & (kind == GOAL_SHIFT) & carried
        drop = free & (kind == DROP) & held & risen
        fired = target | goal | drop
        trig = trig.replace(
            carry0=carry0,
            fired_at=jnp.where(fired, t, trig.fired_at).astype(jnp.int32),
            open_left=jnp.where(drop, self.cfg.drop_steps, trig.open_left).astype(jnp.int32),
        )
        return trig, target, goal

    def commands(self) -> bool:
        """Whether this generator's events may get counterfactual directives."""
        return self.can_command and self.cfg.counterfactual > 0

    def _follow(self, es_next, trig, keys, t, out, fired, p):
        """The expert told what a directive asks (`counter_directive`): after an event whose
        directive is the other side's, a pick-side one starts the pick over (the expert's APPROACH:
        the gripper opens, what it held falls) and PLACE's carries, lowers and releases at the goal
        as if the target were in the hand (`libero_expert.pretend_held`), after which the expert
        takes the task up again (APPROACH). An event during a commanded place (the teacher fires
        again on the hand it left: an empty grasp is seen every other step until the jaws move off)
        keeps it going, with its directive. `fired` (N,) bool: this step's observable events. ->
        (es_next, trig, commanded (N,) bool, the directive's stage (N,))."""
        keep = fired & trig.placing
        fresh = fired & ~keep
        commanded, stage = counter_directive(keys, t, out.recovery_stage, fresh, p)
        base = self.place_offset
        done = trig.placing & ~fired & (es_next.phase == expert.Phase.DONE + base)  # the place is over
        place = commanded & (stage == Stage.PLACE)
        pick = commanded & ~place
        phase = jnp.where(pick | done, expert.Phase.APPROACH + base, es_next.phase)
        phase = jnp.where(place, expert.Phase.MOVE + base, phase)
        es_next = es_next.replace(
            phase=phase.astype(jnp.int32), timer=jnp.where(commanded | done, 0, es_next.timer).astype(jnp.int32)
        )
        placing = jnp.where(fresh, place, trig.placing & ~done)
        stage = jnp.where(keep, jnp.int32(Stage.PLACE), stage).astype(jnp.int32)
        return es_next, trig.replace(placing=placing), commanded | keep, stage

    def _look(self, label, es, es_next, trig, priv):
        """The look-again rise (`DemoConfig.look_again`): in worlds `trig.looking` the label is
        straight up at the expert's gain (`expert.ExpertConfig.pos_gain`), the gripper open, the
        hand's orientation held, and the expert waits in its phase (timer 0) until the hand is within
        LOOK_TOL of the height it started at. -> (label, es_next, trig)."""
        up = trig.look_z - priv.eef_pos[:, 2]
        looking = trig.looking & (up > LOOK_TOL)
        gain = libero_expert.CONFIG.pos_gain / robot.ControllerConfig.pos_scale
        z = jnp.clip(gain * up, -1.0, 1.0)
        rise = jnp.zeros_like(label).at[:, 2].set(z).at[:, 6].set(-1.0)
        label = jnp.where(looking[:, None], rise, label)
        es_next = select_worlds(looking, es.replace(timer=jnp.zeros_like(es.timer)), es_next)
        return label, es_next, trig.replace(looking=looking)

    def _tick(self, state, es, ts, ev, trig, priv, sched, keys, sigma, live, p):
        """One step of every world: the expert's clean action (the label), DART noise, the
        perturbations due, the env step, the goal test, the teacher and (`commands`) the
        counterfactual directives (`_follow`; `p` their share); worlds not `live` (N,) bool (no
        episode) hold still and fire nothing. -> (state, es, ts, ev, trig, priv, outputs: label,
        executed (N, 7), success, stage, failure, recovery (N,): the directive's stage at an event,
        commanded (N,) bool)."""
        env, t = self.env, state.t
        contacts = libero_expert.mjx_contacts(state.data)
        if self.commands():
            label, es_next = self.act(state.data, contacts, es, trig.placing)
        else:
            label, es_next = self.act(state.data, contacts, es)
        label = label.astype(jnp.float32)
        if self.cfg.look_again:
            label, es_next, trig = self._look(label, es, es_next, trig, priv)
        executed = jnp.clip(label + dart_noise(keys, t, sigma), -1.0, 1.0)
        if self.allowed:
            trig, due_target, due_goal = self._due(trig, es, priv, t, live)
            executed = executed.at[:, 6].set(jnp.where(trig.open_left > 0, -1.0, executed[:, 6]))
            trig = trig.replace(open_left=jnp.maximum(trig.open_left - 1, 0))
        executed = jnp.where(live[:, None], executed, jnp.asarray(libero_env.WAIT_ACTION, jnp.float32))
        if self.pert is not None:
            # Window timing with each world's step set when its trigger is due: perturb applies the
            # shift after this step's physics, so the next observation shows it.
            sched = sched.replace(
                target_step=jnp.where(due_target, 0, NEVER).astype(jnp.int32),
                goal_step=jnp.where(due_goal, 0, NEVER).astype(jnp.int32),
            )
            state, ev, _ = self.pert.step(state, sched, ev, executed)
        else:
            state = env.step(state, executed)
        ok = env.success(state)
        priv = env.privileged(state)
        ts, out = self.teacher.step(ts, priv, ok)
        recovery, commanded = out.recovery_stage, jnp.zeros_like(ok, bool)
        fired = observable_events(out.failure) & live
        if self.commands():
            es_next, trig, commanded, recovery = self._follow(es_next, trig, keys, t, out, fired, p)
        if self.cfg.look_again:  # a re-approach directive (its own or commanded): look again first
            trig = trig.replace(looking=jnp.where(fired, recovery == Stage.APPROACH, trig.looking))
        outputs = {
            "label": label,
            "executed": executed,
            "success": ok,
            "stage": out.stage,
            "failure": out.failure,
            "recovery": recovery,
            "commanded": commanded,
        }
        return state, es_next, ts, ev, trig, priv, outputs


class Episode(NamedTuple):
    """One world's recorded episode (host arrays, T steps)."""

    agentview: np.ndarray  # (T, 224, 224, 3) uint8
    wrist: np.ndarray  # (T, 224, 224, 3) uint8
    state: np.ndarray  # (T, 8) float32
    label: np.ndarray  # (T, 7) float32
    executed: np.ndarray  # (T, 7) float32
    stage: np.ndarray  # (T,) int8
    failure: np.ndarray  # (T,) int8
    recovery: np.ndarray  # (T,) int8 the directive's stage at an event
    commanded: np.ndarray  # (T,) bool the event's directive is a counterfactual one
    success: bool
    outcome: str  # what the perturbation did ("" for none)


ROWS = ("agentview", "wrist", "state", "label", "executed", "stage", "failure", "recovery", "commanded")  # per step


def run_stream(gen: Generator, episodes, draws: Draws, keys: np.ndarray, caps: np.ndarray, bar=None):
    """Streams episodes (E,) (their draws, keys (E, 2), step caps (E,)) through the env's N
    worlds: each runs until success or its cap; a world whose episode ended takes the next one
    (`REFILL_AT`; worlds past the last hold still). Yields (index into `episodes`, Episode) as
    each ends."""
    env, n, total = gen.env, gen.env.nworld, len(episodes)
    episodes = np.asarray(episodes)
    want = max(1, math.ceil(REFILL_AT * n))
    slot = np.full(n, -1)  # each world's episode (index into `episodes`; -1: none)
    src = np.zeros(n, np.int64)  # the episode each world was last reset to (kept while it idles)
    steps, success = np.zeros(n, np.int64), np.zeros(n, bool)
    buf: list = [None] * n
    carry = sched = keys_d = None
    sigma, p = jnp.float32(gen.cfg.dart), jnp.float32(gen.cfg.counterfactual)
    started = t = 0
    while True:
        idle = np.flatnonzero(slot < 0)
        left = total - started
        if left and len(idle) and (len(idle) >= min(want, left) or len(idle) == n):
            fill = idle[:left]
            slot[fill] = src[fill] = np.arange(started, started + len(fill))
            started += len(fill)
            steps[fill], success[fill] = 0, False
            for i in fill:
                buf[i] = {k: [] for k in ROWS}
            mask = np.zeros(n, bool)
            mask[fill] = True
            fresh = gen.begin(env.reset(episodes[src]), *(jnp.asarray(a[src]) for a in draws), jnp.asarray(keys[src]))
            if carry is None or mask.all():
                carry, sched = fresh
            else:
                carry, sched = gen.pick(jnp.asarray(mask), fresh, (carry, sched))
            keys_d = jnp.asarray(keys[src])
        live = np.flatnonzero(slot >= 0)
        if not len(live):
            return
        obs = env.observe(carry[0], images="policy")
        views = {
            "agentview": np.asarray(gen.store(obs["agentview"])),
            "wrist": np.asarray(gen.store(obs["wrist"])),
            "state": np.asarray(obs["state"], np.float32),
        }
        *carry, out = gen.tick(*carry, sched, keys_d, sigma, jnp.asarray(slot >= 0), p)
        carry = tuple(carry)
        if t == 0:
            warp_graphs.cap()
        t += 1
        out = jax.device_get(out)
        rows = {k: (views[k] if k in views else out[k])[live] for k in ROWS}  # copies: idle worlds' go
        for j, i in enumerate(live):
            for k in ROWS:
                buf[i][k].append(rows[k][j])
        steps[live] += 1
        success[live] |= out["success"][live]
        ended = live[success[live] | (steps[live] >= caps[slot[live]])]
        if bar is not None and t % 10 == 0:
            bar.set_postfix(step=t, running=len(live))
        if not len(ended):
            continue
        ev, trig = carry[3], carry[4]
        marks = jax.device_get((None if ev is None else (ev.target, ev.goal), trig.fired_at))
        for i in ended:
            j, b = int(slot[i]), buf[i]
            slot[i], buf[i] = -1, None
            if bar is not None:
                bar.update(1)
            yield (
                j,
                Episode(
                    agentview=np.stack(b["agentview"]),
                    wrist=np.stack(b["wrist"]),
                    state=np.stack(b["state"]).astype(np.float32),
                    label=np.stack(b["label"]).astype(np.float32),
                    executed=np.stack(b["executed"]).astype(np.float32),
                    stage=np.asarray(b["stage"], np.int8),
                    failure=np.asarray(b["failure"], np.int8),
                    recovery=np.asarray(b["recovery"], np.int8),
                    commanded=np.asarray(b["commanded"], bool),
                    success=bool(success[i]),
                    outcome=outcome(int(draws.kind[j]), marks, i),
                ),
            )


def outcome(kind: int, marks, i: int) -> str:
    """What world i's perturbation did: perturb's Shift of a shift, applied / pending of a drop,
    "" for none; marks = ((events' target, goal) (N,) or None, triggers' fired_at (N,))."""
    shifts, fired_at = marks
    if kind in (TARGET_SHIFT, GRASP_SHIFT):
        return perturb.Shift(int(shifts[0][i])).name.lower()
    if kind == GOAL_SHIFT:
        return perturb.Shift(int(shifts[1][i])).name.lower()
    if kind == DROP:
        return "applied" if fired_at[i] >= 0 else "pending"
    return ""


def episode_demos(gen: Generator, ep: Episode, attrs: dict) -> list:
    """An episode's demos (`train.policy.Demo`), one per prompt segment (`segments`)."""
    out = []
    for k, seg in enumerate(segments(ep.failure, ep.stage, ep.recovery, gen.cfg.horizon, gen.cfg.directive_span)):
        sl = slice(seg.start, seg.stop)
        commanded = seg.stage >= 0 and bool(ep.commanded[seg.start - 1])  # the event's row: the step before
        if seg.stage < 0:
            prompt, failure, stage = gen.env.prompt, "", ""
        else:
            failure, stage = Failure(seg.failure).name.lower(), Stage(seg.stage).name.lower()
            record = prompts.RecoveryRecord(Stage(seg.stage), gen.object, gen.goal, failure)
            prompt = prompts.recovery_prompt(gen.env.prompt, record)
        out.append(
            Demo(
                agentview=ep.agentview[sl],
                wrist=ep.wrist[sl],
                state=ep.state[sl],
                actions=ep.label[sl],
                prompt=prompt,
                attrs={
                    **attrs,
                    "segment": k,
                    "t0": seg.start,
                    "failure": failure,
                    "recovery_stage": stage,
                    "commanded": commanded,
                },
                extra={
                    "executed_actions": ep.executed[sl],
                    "labels/stage": ep.stage[sl],
                    "labels/failure": ep.failure[sl],
                    "labels/t": np.arange(seg.start, seg.stop, dtype=np.int32),
                },
            )
        )
    return out


# ---- the folder ----------------------------------------------------------------------------------


def open_folder(out: str, cfg: DemoConfig) -> dict:
    """The manifest of `out` (created with this run's settings for a new folder). UsageError if
    `out` is a file, unreadable, holds another format, or was made with other settings; nothing is
    changed then."""
    path = os.path.join(out, MANIFEST)
    record = {"by": GENERATOR, **cfg.record()}
    if os.path.exists(out) and not os.path.isdir(out):
        cli.fail(f"--out {out} is a file; pass a folder for the demonstrations")
    if not os.path.exists(path):
        if os.path.isdir(out) and os.listdir(out):
            cli.fail(f"--out {out} holds files but no {MANIFEST}; pass an empty or new folder")
        try:
            os.makedirs(out, exist_ok=True)
        except OSError as e:
            cli.fail(f"cannot create --out {out} ({e.strerror or e}); pass a folder you can write")
        manifest = {"format": FORMAT, "suite": cfg.suite, "generator": record, "shards": {}}
        cli.write_json(path, manifest)
        return manifest
    try:
        manifest = _load(path)
        stored, shards = manifest.get("generator"), manifest["shards"]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        cli.fail(f"{path} is not a readable demonstration manifest ({type(e).__name__}: {e}); move the folder away")
    if manifest.get("format") != FORMAT or not isinstance(shards, dict):
        cli.fail(f"{path} has format {manifest.get('format')!r}; expected {FORMAT!r}: use another --out")
    if stored != record:
        if not isinstance(stored, dict):
            cli.fail(f"{out} holds demonstrations not made by {GENERATOR}; use another --out")
        diff = sorted(k for k in set(stored) | set(record) if stored.get(k) != record.get(k))
        cli.fail(
            f"{out} holds demonstrations made with other settings ({', '.join(diff)} differ); use another --out, "
            "or the same arguments to resume"
        )
    return manifest


def _load(path: str) -> dict:
    with open(path) as f:
        return json.load(f)


def summarize(out: str, manifest: dict) -> dict:
    """Counts over every shard of the folder."""
    shards = manifest["shards"].values()
    segs: dict[str, int] = {}
    kinds: dict[str, dict] = {}
    for s in shards:
        for k, v in s.get("recovery_segments", {}).items():
            segs[k] = segs.get(k, 0) + v
        for kind, ok, outcome in zip(s.get("kinds", []), s.get("success", []), s.get("outcomes", [])):
            entry = kinds.setdefault(kind, {"episodes": 0, "success": 0, "outcomes": {}})
            entry["episodes"] += 1
            entry["success"] += int(ok)
            if outcome:
                entry["outcomes"][outcome] = entry["outcomes"].get(outcome, 0) + 1
    steps = sum(sum(s["steps"]) for s in shards)
    size = sum(os.path.getsize(os.path.join(out, name)) for name in manifest["shards"])
    episodes = sum(len(s.get("episodes", [])) for s in shards)
    succeeded = sum(sum(s.get("success", [])) for s in shards)
    return {
        "out": out,
        "suite": manifest["suite"],
        "shards": len(manifest["shards"]),
        "episodes": episodes,
        "succeeded": succeeded,
        "kept": sum(sum(s.get("kept", [])) for s in shards),
        "failed": episodes - succeeded,
        "demos": sum(len(s["demos"]) for s in shards),
        "steps": steps,
        "recovery_segments": dict(sorted(segs.items())),
        "recovery_steps": sum(s.get("recovery_steps", 0) for s in shards),
        "commanded_segments": sum(s.get("commanded_segments", 0) for s in shards),
        "kinds": kinds,
        "bytes": size,
        "bytes_per_step": round(size / steps) if steps else None,
    }


# ---- command line --------------------------------------------------------------------------------


def parse_args(argv) -> tuple[DemoConfig, str, float, str]:
    """The command line -> (DemoConfig, --out, --flush-seconds, --compression); UsageError (exit 2) for what cannot work, before any
    scene is built."""
    d = DemoConfig()
    ap = cli.parser(__doc__)
    ap.add_argument("--suite", required=True, help=f"one of {', '.join(suites.LIBERO_SUITES)}")
    ap.add_argument("--out", required=True, help="demonstration folder (created; a rerun resumes in it)")
    ap.add_argument("--tasks", default=None, help="comma-separated task indices or BDDL stems (default: all)")
    ap.add_argument("--init-states", default="0:50", help="initial states (episodes), A:B (B excluded) or 0,3,7")
    ap.add_argument("--repeats", type=int, default=d.repeats, help="episodes per initial state")
    ap.add_argument("--placements", choices=suites.INIT_STATES, default=d.placements)
    ap.add_argument("--worlds", type=int, default=d.worlds, help="worlds in flight; episodes per shard")
    ap.add_argument(
        "--image-size",
        type=int,
        choices=IMAGE_SIZES,
        default=d.image_size,
        help="stored views [px]: 224 as the policy receives them, or 112, its working resolution "
        "(bc.pooled_views: a quarter of the bytes); default %(default)s",
    )
    ap.add_argument("--dart", type=float, default=d.dart, help="sigma of the arm noise [action units]")
    ap.add_argument("--recovery-fraction", type=float, default=d.recovery_fraction)
    ap.add_argument(
        "--kinds",
        default=",".join(d.kinds),
        help=f"perturbations: some of {', '.join(KINDS[1:])}, each NAME or NAME:W (drawn W times as often)",
    )
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--max-steps", type=int, default=None, help="step cap of every episode (default: openpi's)")
    ap.add_argument("--keep-failed", action="store_true", help="write episodes that did not succeed too")
    ap.add_argument(
        "--directive-span",
        choices=SPANS,
        default=d.directive_span,
        help="budget: a directive labels the horizon's steps after an event, as the loop sends it; stage: "
        "until the teacher's stage passes the recovery stage",
    )
    ap.add_argument(
        "--counterfactual",
        type=float,
        default=d.counterfactual,
        help="share of events whose directive is the other side's, which the expert then follows "
        "(a pick-side stage gets the place's, a carry-side one a pick-side one); default %(default)s",
    )
    ap.add_argument(
        "--look-again",
        action="store_true",
        help="after a re-approach directive the expert first rises to the height its hand started at "
        "(the wrist camera sees the table around it again), then re-approaches",
    )
    ap.add_argument(
        "--flush-seconds",
        type=float,
        default=0.0,
        help="also write a shard of the episodes ended so far every S seconds (a time-boxed job keeps "
        "them; the data do not change); default: a shard per --worlds episodes only",
    )
    ap.add_argument(
        "--compression",
        choices=COMPRESSIONS,
        default="gzip",
        help="how shards store the views: gzip (smallest), lzf (faster), none (fastest to write and read, "
        "~1.6x gzip's size); readers need not know, shards of one folder may differ",
    )
    args = ap.parse_args(argv)
    with cli.bad_input():
        if args.suite not in suites.LIBERO_SUITES:
            raise ValueError(
                f"--suite {args.suite!r}: the port builds {', '.join(suites.LIBERO_SUITES)} of LIBERO's suites"
            )
        tasks = tuple(suites.task_list("libero", args.suite, args.tasks))
        if not tasks:
            raise ValueError(f"--tasks {args.tasks!r} names no task")
        count = libero_env.table_size(args.placements)
        inits = libero_data.parse_inits(args.init_states, count)
        kinds = parse_kinds(args.kinds)
        if args.worlds < 1 or args.repeats < 1:
            raise ValueError(f"--worlds and --repeats must be >= 1; got {args.worlds}, {args.repeats}")
        if not (math.isfinite(args.dart) and args.dart >= 0):
            raise ValueError(f"--dart {args.dart}: pass a noise sigma >= 0 in action units (e.g. 0.1)")
        if not 0.0 <= args.recovery_fraction <= 1.0:
            raise ValueError(f"--recovery-fraction {args.recovery_fraction} is not a fraction in [0, 1]")
        if not 0.0 <= args.counterfactual <= 1.0:
            raise ValueError(f"--counterfactual {args.counterfactual} is not a fraction in [0, 1]")
        if args.max_steps is not None and args.max_steps < 1:
            raise ValueError(f"--max-steps {args.max_steps}: pass a step cap >= 1")
        if not (math.isfinite(args.flush_seconds) and args.flush_seconds >= 0):
            raise ValueError(f"--flush-seconds {args.flush_seconds}: pass seconds >= 0 (0: per --worlds episodes)")
        replay.check_assets(args.suite, tasks[0])
    return (
        DemoConfig(
            suite=args.suite,
            tasks=tasks,
            inits=tuple(inits),
            repeats=args.repeats,
            placements=args.placements,
            worlds=args.worlds,
            image_size=args.image_size,
            dart=args.dart,
            recovery_fraction=args.recovery_fraction,
            kinds=kinds,
            seed=args.seed,
            max_steps=args.max_steps,
            keep_failed=args.keep_failed,
            directive_span=args.directive_span,
            counterfactual=args.counterfactual,
            look_again=args.look_again,
        ),
        args.out,
        args.flush_seconds,
        args.compression,
    )


def parse_kinds(text: str) -> tuple[str, ...]:
    """--kinds "target_shift:3,drop" -> the kinds a recovery episode draws from, uniformly, each
    repeated by its weight, in KINDS order: ("target_shift",) * 3 + ("drop",). ValueError naming
    what to pass."""
    counts = dict.fromkeys(KINDS[1:], 0)
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        name, _, weight = part.partition(":")
        if name not in counts or weight and not (weight.isdigit() and int(weight) >= 1):
            raise ValueError(
                f"--kinds {text!r}: pass some of {', '.join(KINDS[1:])}, each NAME or NAME:W with a whole weight W >= 1"
            )
        counts[name] += int(weight or 1)
    if not any(counts.values()):
        raise ValueError(f"--kinds {text!r}: pass some of {', '.join(KINDS[1:])}")
    return tuple(k for k in KINDS[1:] for _ in range(counts[k]))


def plan(cfg: DemoConfig) -> list[int]:
    """Every task's episodes in the order they stream: the initial states, once per repeat."""
    count = libero_env.table_size(cfg.placements)
    return [i + count * r for r in range(cfg.repeats) for i in cfg.inits]


def shard_name(task: int, part: int) -> str:
    return f"task{task:02d}_part{part:04d}.hdf5"


def listed(manifest: dict, task: int) -> tuple[set[int], int]:
    """(episodes of `task` the folder's shards list, the number its next shard takes)."""
    done, parts = set(), []
    prefix = shard_name(task, 0)[: -len("0000.hdf5")]
    for name, entry in manifest["shards"].items():
        if entry.get("task") == task:
            done.update(int(e) for e in entry.get("episodes", []))
            if name.startswith(prefix):
                parts.append(int(name[len(prefix) : -len(".hdf5")]))
    return done, max(parts, default=-1) + 1


def generator(cfg: DemoConfig, task: int) -> Generator:
    """The compiled generator of `task` (one at a time, kept for a rerun)."""
    # (whether events get counterfactual directives changes the traced step; their share does not)
    key = (
        cfg.suite,
        task,
        cfg.worlds,
        cfg.placements,
        cfg.drop_steps,
        cfg.image_size,
        cfg.counterfactual > 0,
        cfg.look_again,
    )
    if key not in _GENERATORS:
        _GENERATORS.clear()
        _GENERATORS[key] = Generator(cfg.suite, task, cfg.worlds, cfg.placements, cfg)
    gen = _GENERATORS[key]
    gen.cfg = cfg
    return gen


def groups(stream, size: int, flush_s: float = 0.0, clock=time.monotonic):
    """Items of `stream` in groups of `size`, and the rest at the end; with `flush_s` > 0 also a
    group of what has come whenever `flush_s` seconds have passed since the last group (checked as
    each item comes). Yields (items, seconds since the last group)."""
    t0, items = clock(), []
    for item in stream:
        items.append(item)
        if len(items) == size or (flush_s > 0 and clock() - t0 >= flush_s):
            yield items, clock() - t0
            t0, items = clock(), []
    if items:
        yield items, clock() - t0


def generate(cfg: DemoConfig, task: int, positions, episodes, bar=None, flush_s: float = 0.0):
    """Streams the task's `episodes` (at `positions` in its list) through `cfg.worlds` worlds;
    yields (demos to write, the shard's manifest entry) each time `cfg.worlds` of them have
    ended (or, with `flush_s` > 0, at the first episode to end `flush_s` seconds after the last
    shard), and once for the rest at the end."""
    gen = generator(cfg, task)
    env = gen.env
    draws = draw(cfg, task, positions, episodes, gen.kinds(cfg.kinds))
    keys = episode_keys(cfg.seed, task, episodes)
    base = env.max_steps if cfg.max_steps is None else cfg.max_steps
    extra = cfg.horizon if cfg.max_steps is None else 0
    caps = np.where(draws.kind != NOMINAL, base + extra, base)
    for ended, seconds in groups(run_stream(gen, episodes, draws, keys, caps, bar), cfg.worlds, flush_s):
        yield shard(gen, task, episodes, draws, sorted(ended, key=lambda x: x[0]), round(seconds, 1))


def shard(gen: Generator, task: int, episodes, draws: Draws, ended: list, seconds: float) -> tuple[list, dict]:
    """Ended episodes [(index into `episodes`, Episode)] -> (their demos, the shard's manifest
    entry; `seconds`: the stream's time since its last shard)."""
    cfg, env = gen.cfg, gen.env
    demos, segs = [], {}
    recovery_steps = commanded = 0
    kept = []
    for j, ep in ended:
        keep = ep.success or cfg.keep_failed
        kept.append(bool(keep))
        if not keep:
            continue
        e = int(episodes[j])
        attrs = {
            "task": task,
            "task_name": env.stem,
            "episode": e,
            "init_state": e % env.episodes,
            "seed": cfg.seed,
            "dart": cfg.dart,
            "kind": KINDS[int(draws.kind[j])],
            "outcome": ep.outcome,
            "success": ep.success,
            "episode_steps": len(ep.label),
        }
        for d in episode_demos(gen, ep, attrs):
            demos.append(d)
            if d.attrs["recovery_stage"]:
                segs[d.attrs["recovery_stage"]] = segs.get(d.attrs["recovery_stage"], 0) + 1
                recovery_steps += len(d.actions)
                commanded += int(d.attrs["commanded"])
    eps = [ep for _, ep in ended]
    info = {
        "task": task,
        "episodes": [int(episodes[j]) for j, _ in ended],
        "success": [ep.success for ep in eps],
        "kept": kept,
        "episode_steps": [len(ep.label) for ep in eps],
        "kinds": [KINDS[int(draws.kind[j])] for j, _ in ended],
        "outcomes": [ep.outcome for ep in eps],
        "events": [[Failure(int(f)).name.lower() for f in ep.failure[observable_events(ep.failure)]] for ep in eps],
        "recovery_segments": {s.name.lower(): segs[s.name.lower()] for s in Stage if s.name.lower() in segs},
        "recovery_steps": recovery_steps,
        "commanded_segments": commanded,
        "seconds": seconds,
    }
    return demos, info


@cli.command
def main(argv=None, progress: bool = True) -> int:
    """`python -m train.demos`; `progress` False hides the bar (tests)."""
    cfg, out, flush_s, compression = parse_args(argv)
    manifest = open_folder(out, cfg)
    episodes = plan(cfg)
    todo = {}
    for task in cfg.tasks:
        done, part = listed(manifest, task)
        todo[task] = ([j for j, e in enumerate(episodes) if e not in done], part)
    total, pending = len(cfg.tasks) * len(episodes), sum(len(p) for p, _ in todo.values())
    t0, count = time.time(), 0
    bar = tqdm(total=total, initial=total - pending, unit="episode", desc=cfg.suite, disable=not progress)
    for task, (positions, part) in todo.items():
        if not positions:
            continue
        for demos, info in generate(cfg, task, positions, [episodes[j] for j in positions], bar, flush_s):
            write_demos(out, demos, cfg.suite, shard=shard_name(task, part), info=info, compression=compression)
            part += 1
            count += len(info["episodes"])
    bar.close()
    summary = summarize(out, _load(os.path.join(out, MANIFEST)))
    summary.update({"written": count, "skipped": total - pending, "seconds": round(time.time() - t0, 1)})
    cli.emit(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
