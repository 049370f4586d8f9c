"""The embedded stand-in for a frozen VLA: the privileged expert with a VLA's weaknesses.

Real VLAs fail under perturbation in recognisable ways; each is a knob of `ScriptedConfig`:

- `horizon`: it plans a chunk of actions (10, like pi0.5-LIBERO) from what it saw at query time and
  an internal model of its own motion (`track_ratio`), open loop until the next query; it decides
  that a motion is done only from what it sees at a query.
- `latch`: it perceives the target's position when it begins reaching for it (APPROACH) and the
  goal's when it begins carrying (MOVE), and does not notice them move in between, except that
  at each query it looks again with probability `notice_prob` (a deterministic function of the
  scenario or episode id and the step, so reruns repeat).
- `check_grasp=False`: it does not check that a grasp took before lifting and carrying.
- `retry=False`: it never goes back on its own after losing the object.

From a command line: `--policy scripted:notice_prob=0.6,retry=true` (eval.run, eval.noassist,
train.collect; the server's `--policy scripted --policy-arg notice_prob=0.6`).

It reads its instruction: a prompt carrying `Immediate recovery: <directive>` (see
`corrector.prompts`) makes it re-perceive and re-enter the stage the directive names, and while
the directive stays in the prompt it is careful: it perceives target and goal at every query (no
latching), checks that its grasp took and goes back for an object it lost (`check_grasp` and
`retry` on), the behaviour the directive asks for. A plain
instruction again (recovery over) leaves it where it is.

Inputs are openpi observations plus `privileged/*` keys (`corrector.policy.privileged`): in-process the loop adds them; over the wire the server's metadata declares
`needs_privileged` and the client adds them (a real openpi server never receives them). Memory
(stage, latched positions, the predicted course of the last chunk) is kept per episode, keyed by
`privileged/episode`; `privileged/t` tells it how many actions of its last chunk ran; its chance
draws are keyed by `privileged/scenario` (seed and condition) when present.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict

import jax
import jax.numpy as jnp
import numpy as np

from corrector import prompts
from corrector.policy import bucket as policy_bucket
from corrector.policy import privileged, registry, stack_replies
from corrector.stages import Stage
from envs_mjx import expert, robot, rotations
from envs_mjx.env import Privileged
from envs_mjx.expert import ExpertConfig, ExpertState, Phase

FINGER_SPEED = 0.005  # m per step: a full 0.04 m finger swing takes 8 control steps
MEMORY_CAP = 200_000  # episodes remembered (oldest forgotten first)
MIN_BUCKET = 8  # batches are padded to a power of two >= this before planning


def bucket(n: int) -> int:
    """The padded batch size for n requests (`corrector.policy.bucket`, at least MIN_BUCKET)."""
    return policy_bucket(n, MIN_BUCKET)


# Stage of each expert phase, and the phase a recovery directive re-enters.
STAGE_OF_PHASE = np.array(
    [
        Stage.APPROACH,
        Stage.ALIGN,
        Stage.GRASP,
        Stage.MOVE,
        Stage.MOVE,
        Stage.PLACE,
        Stage.PLACE,
        Stage.SUCCESS,
        Stage.SUCCESS,
    ],
    np.int32,
)


@dataclasses.dataclass(frozen=True)
class ScriptedConfig:
    horizon: int = 10  # actions per chunk
    latch: bool = True  # perceive target / goal only when reaching / carrying begins
    notice_prob: float = 0.3  # chance per query of perceiving target and goal anyway
    check_grasp: bool = False
    retry: bool = False
    track_ratio: float = 0.87  # fraction of a commanded displacement its motion model assumes (measured)
    expert: ExpertConfig = ExpertConfig()

    def __post_init__(self):
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ValueError(f"horizon must be an integer >= 1 (actions per chunk), got {self.horizon!r}")
        for name in ("notice_prob", "track_ratio"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{name} must be a number, got {value!r}")
        if not 0.0 <= self.notice_prob <= 1.0:
            raise ValueError(
                f"notice_prob must be in [0, 1] (chance per query of perceiving target and goal), "
                f"got {self.notice_prob!r}"
            )
        if not self.track_ratio > 0:
            raise ValueError(f"track_ratio must be > 0, got {self.track_ratio!r}")
        for name in ("latch", "check_grasp", "retry"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")


@dataclasses.dataclass
class _Memory:
    """One episode's memory (NumPy)."""

    t: int  # env step of the last query
    chunk: dict  # predicted ExpertState fields after each action of the last chunk, each (H, ...)
    stage_seen: int  # stage at the last query (-1: none yet)
    target_pos: np.ndarray
    target_quat: np.ndarray
    goal_pos: np.ndarray
    prompt: str


class ScriptedPolicy:
    """In-process stand-in VLA. `infer_batch` plans all B chunks in one jitted call, padded to a
    power-of-two batch (`bucket`) so that it compiles a handful of times per task."""

    def __init__(self, cfg: ScriptedConfig = ScriptedConfig()):
        self.cfg = cfg
        self.ecfg = dataclasses.replace(cfg.expert, check_grasp=cfg.check_grasp, retry=cfg.retry, track_held=False)
        knobs = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.name != "expert"}
        self.metadata = {
            "policy": "scripted",
            "action_horizon": cfg.horizon,
            "needs_privileged": True,
            "needs_images": False,
            "config": knobs,
        }  # the resolved knobs: part of a run's protocol
        self.last_errors: dict[int, str] = {}
        self._memory: OrderedDict[int, _Memory] = OrderedDict()
        self._plans: dict = {}
        self.traces = 0  # plan compilations (one per task and batch-size bucket)

    # --- protocol ---------------------------------------------------------------------------
    def infer(self, obs: dict) -> dict:
        return {"actions": self.infer_batch([obs])[0]}

    def infer_batch(self, obs_list: list[dict]) -> np.ndarray:
        self.last_errors = {}
        for i, o in enumerate(obs_list):
            missing = [
                f"privileged/{n}" for n in (*privileged.PRIVILEGED_KEYS, "episode", "t") if f"privileged/{n}" not in o
            ]
            if missing:
                raise ValueError(
                    f"observation {i} lacks {missing}: the scripted policy needs privileged state "
                    "(the loop adds it in-process; over the wire the client does, because the "
                    "server's metadata says needs_privileged)"
                )
        consts = privileged.task_consts(obs_list[0])
        for i, o in enumerate(obs_list[1:], 1):
            if privileged.task_consts(o) != consts:
                raise ValueError(f"observation {i} is from another task than observation 0; send one task per batch")
        mems = [self._recall(o) for o in obs_list]
        belief, es, careful = self._belief(obs_list, mems)
        n = len(obs_list)
        # NumPy padding: an eager jnp.pad would itself compile once per batch size.
        pad = lambda x: np.pad(x, [(0, bucket(n) - n)] + [(0, 0)] * (x.ndim - 1), mode="edge")  # noqa: E731
        actions, chunk = self._plan(consts)(*jax.tree.map(pad, (belief, es, careful)))
        actions, chunk = np.asarray(actions)[:n], jax.tree.map(lambda v: np.asarray(v)[:n], chunk)
        for i, (o, m) in enumerate(zip(obs_list, mems)):
            m.t = int(o["privileged/t"])
            m.chunk = {f: v[i] for f, v in chunk.items()}
            self._remember(int(o["privileged/episode"]), m)
        return stack_replies(list(actions), self.cfg.horizon)

    # --- memory and perception --------------------------------------------------------------
    def _recall(self, o: dict) -> _Memory:
        """The episode's memory; a fresh one for an unseen episode or one whose clock went back."""
        ep, t = int(o["privileged/episode"]), int(o["privileged/t"])
        m = self._memory.get(ep)
        if m is not None and t > m.t:
            return m
        es = expert.init_state(1)
        init = {f: np.asarray(getattr(es, f)) for f in ("phase", "timer", "offset", "grasp_z")}  # each (1, ...)
        # t - 1: "one action ago", so `_belief` starts from the initial state.
        return _Memory(
            t=t - 1,
            chunk=init,
            stage_seen=-1,
            target_pos=o["privileged/target_pos"],
            target_quat=o["privileged/target_quat"],
            goal_pos=o["privileged/goal_pos"],
            prompt="",
        )

    def _remember(self, ep: int, m: _Memory) -> None:
        self._memory[ep] = m
        self._memory.move_to_end(ep)
        while len(self._memory) > MEMORY_CAP:
            self._memory.popitem(last=False)

    def _belief(self, obs_list, mems):
        """What the policy believes at query time: its own state advanced by the actions that ran,
        the robot as observed, target and goal as latched. Applies recovery prompts. -> (belief,
        expert state, careful (B,) bool: a directive is in the prompt)."""
        rows = []
        for o, m in zip(obs_list, mems):
            ran = int(o["privileged/t"]) - m.t  # actions of the last chunk executed since
            h = len(m.chunk["phase"])
            j = min(max(ran, 1), h) - 1
            st = {f: v[j] for f, v in m.chunk.items()}
            prompt = str(o.get("prompt", ""))
            _, stage = prompts.parse(prompt)
            fresh = stage is not None and prompt != m.prompt  # a new directive: re-perceive, re-enter
            if fresh:
                st = self._reenter(st, stage, o)
            m.prompt = prompt
            cur = int(STAGE_OF_PHASE[int(st["phase"])])
            begins = cur != m.stage_seen
            # While a directive is in the prompt it attends: it perceives target and goal at every query.
            look = stage is not None or not self.cfg.latch or self._notices(o)
            if look or (begins and cur == Stage.APPROACH):
                m.target_pos, m.target_quat = o["privileged/target_pos"], o["privileged/target_quat"]
            if look or (begins and cur == Stage.MOVE):
                m.goal_pos = o["privileged/goal_pos"]
            m.stage_seen = cur
            rows.append((o, m, st, stage is not None))
        n = len(rows)
        stack = lambda key: np.stack([r[0][f"privileged/{key}"] for r in rows])  # noqa: E731
        rim = stack("rim_dir")
        belief = Privileged(
            obj_pos=np.stack([r[1].target_pos for r in rows])[:, None],
            obj_quat=np.stack([r[1].target_quat for r in rows])[:, None],
            obj_vel=np.zeros((n, 1, 3)),
            fixture_pos=np.zeros((n, 0, 3)),
            fixture_yaw=np.zeros((n, 0)),
            goal_pos=np.stack([r[1].goal_pos for r in rows]),
            eef_pos=stack("eef_pos"),
            eef_mat=stack("eef_mat"),
            eef_vel=stack("eef_vel"),
            fingers=stack("fingers"),
            touching=np.zeros((n, 3, 3), bool),
            rim_dir=rim if np.isfinite(rim).all() else None,  # per world where the scene chooses it
        )
        es = ExpertState(**{f: np.stack([r[2][f] for r in rows]) for f in ("phase", "timer", "offset", "grasp_z")})
        careful = np.array([r[3] for r in rows])
        return belief, es, careful

    def _notices(self, o: dict) -> bool:
        if self.cfg.notice_prob <= 0:
            return False
        # Keyed by the scenario (seed, condition) where the loop gives it, so every configuration
        # of a seed draws alike until their courses part; else by the episode.
        key = int(o.get("privileged/scenario", o["privileged/episode"]))
        rng = np.random.default_rng([key & 0x7FFFFFFF, int(o["privileged/t"])])
        return bool(rng.random() < self.cfg.notice_prob)

    def _reenter(self, st: dict, stage: Stage, o: dict) -> dict:
        gap = float(o["privileged/fingers"][0] - o["privileged/fingers"][1])
        holding = int(st["phase"]) in (Phase.LIFT, Phase.MOVE, Phase.LOWER) and gap > self.ecfg.empty_gap
        if stage in (Stage.MOVE, Stage.PLACE) and holding:
            phase = Phase.LIFT  # carry (again) toward the goal as perceived now
        else:
            phase = Phase.APPROACH  # open, find the object where it is now, grasp again
        return {**st, "phase": np.int32(phase), "timer": np.int32(0)}

    # --- planning ---------------------------------------------------------------------------
    def _plan(self, consts):
        """Jitted (belief, state) -> (actions (B, H, 7), predicted states (B, H)) for one task."""
        if consts not in self._plans:
            ecfg, cfg = self.ecfg, self.cfg
            ccfg = robot.ControllerConfig()
            # Stage changes that need to see a position reached are decided on the observation at
            # query time only: a motion model running ahead of the lagging arm would close the
            # gripper before the hand is there. Within the chunk, timers still run.
            act = jax.vmap(lambda p, s, sees: expert.act_one(p, s, consts, ecfg, sees), in_axes=(0, 0, None))
            careful_cfg = dataclasses.replace(ecfg, check_grasp=True, retry=True)
            act_careful = jax.vmap(
                lambda p, s, sees: expert.act_one(p, s, consts, careful_cfg, sees), in_axes=(0, 0, None)
            )

            def predict(p: Privileged, a):
                """The policy's motion model: commanded displacement x track_ratio."""
                step = cfg.track_ratio * ccfg.pos_scale * a[:, :3]
                rot = jax.vmap(rotations.axisangle_to_mat)(cfg.track_ratio * ccfg.rot_scale * a[:, 3:6])
                close = a[:, 6] > 0
                target_gap = jnp.where(close, 0.0, robot.FINGER_RANGE)
                f = p.fingers[:, 0] + jnp.clip(target_gap - p.fingers[:, 0], -FINGER_SPEED, FINGER_SPEED)
                return p.replace(
                    eef_pos=p.eef_pos + step,
                    eef_mat=rot @ p.eef_mat,
                    eef_vel=step / 0.05,
                    fingers=jnp.stack([f, -f], axis=-1),
                )

            def plan(belief, es, careful):
                self.traces += 1  # at trace time only: one per compiled batch size

                def body(carry, k):
                    p, s = carry
                    a, s1 = act(p, s, k == 0)
                    a2, s2 = act_careful(p, s, k == 0)
                    a = jnp.where(careful[:, None], a2, a)
                    s = jax.tree.map(lambda u, v: jnp.where(careful.reshape((-1,) + (1,) * (u.ndim - 1)), v, u), s1, s2)
                    holding = (s.phase >= Phase.LIFT) & (s.phase <= Phase.LOWER)
                    p = predict(p, a)
                    obj = jnp.where(holding[:, None], p.eef_pos + s.offset, p.obj_pos[:, 0])
                    p = p.replace(obj_pos=obj[:, None])
                    return (p, s), (a, s)

                _, (actions, states) = jax.lax.scan(body, (belief, es), jnp.arange(cfg.horizon))
                chunk = {f: jnp.swapaxes(getattr(states, f), 0, 1) for f in ("phase", "timer", "offset", "grasp_z")}
                return jnp.swapaxes(actions, 0, 1), chunk

            self._plans[consts] = jax.jit(plan)
        return self._plans[consts]


@registry.register("scripted")
def make_scripted(**kwargs) -> ScriptedPolicy:
    """`ScriptedConfig`'s knobs as keywords (`--policy scripted:notice_prob=0.6,retry=true`)."""
    knobs = [f.name for f in dataclasses.fields(ScriptedConfig) if f.name != "expert"]
    unknown = sorted(set(kwargs) - set(knobs))
    if unknown:
        raise ValueError(f"scripted policy has no knob {', '.join(unknown)}; its knobs: {', '.join(knobs)}")
    return ScriptedPolicy(ScriptedConfig(**kwargs))
