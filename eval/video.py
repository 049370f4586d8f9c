"""Re-simulated episodes of a results folder as GIFs, with the monitor's view of them.

    v = replay("results/NAME", "libero_object:0:rule_prompt:combined:3", out_dir)   # -> v["path"]
    md = videos_markdown([v])                                                   # report.md's Videos

A replay re-simulates the episode from its seed under the folder's protocol (the same episode id,
so the stand-in policy draws the same) with a `Filmstrip` observing world 0: both 112 px views
(agent view, wrist) every FRAME_EVERY env steps and, after every step, the monitor's risk (learned
verifier) or alarm (rule teacher) and the stage it sees. `render_gif` lays the views side by side
with a caption (title, step, the directive's stage while a recovery prompt is in force) and, for a
configuration with a monitor, a strip under them: the risk over time against the threshold of the
gate that monitor ran (`gate_tau`), the stage as a colour band, and ticks at triggers. On the same
backend the replay reproduces the stored record (checked; a mismatch is reported, e.g. across GPU
runs).
"""

from __future__ import annotations

import dataclasses
import math
import os

import jax
import numpy as np

from corrector.gate import SAMPLE_EVERY
from corrector.hooks import Observer
from corrector.stages import PREDICTED, Stage
from eval import store as store_mod
from eval.compare import same_record
from eval.labels import config_label

FRAME_EVERY = SAMPLE_EVERY  # env steps between video frames: the monitor's sampling stride
STEP_MS = 50  # one env (control) step at 20 Hz
FRAME_MS = FRAME_EVERY * STEP_MS  # GIF frame duration: real time
VIDEO_SCALE = 2  # 112 px views are shown at 224 px
CAPTION_HEIGHT = 14  # px of the caption line under the views
STRIP_HEIGHT = 56  # px of the risk / stage strip
STAGE_BAND = STRIP_HEIGHT // 4  # px of the stage colour band at the strip's foot
STRIP_GAP = 2  # px between the risk plot and the stage band
PLOT_HEIGHT = STRIP_HEIGHT - STAGE_BAND - STRIP_GAP  # px of the risk plot, risk 1 at its top row
READOUT_WIDTH = 120  # px from the right edge where the current risk / stage is written
LINE_WIDTH = 2  # px of the risk curve and the trigger ticks

BACKGROUND = (255, 255, 255)
TEXT_COLOUR = (0, 0, 0)
THRESHOLD_COLOUR = (190, 190, 190)
RISK_COLOUR = (220, 30, 30)
TRIGGER_COLOUR = (0, 0, 0)
STAGE_COLOURS = [
    (66, 133, 244),
    (0, 172, 193),
    (251, 188, 4),
    (52, 168, 83),
    (171, 71, 188),
    (120, 120, 120),
    (234, 67, 53),
]  # by Stage value: APPROACH .. PLACE, SUCCESS, UNKNOWN_FAILURE


# --- observing a replay --------------------------------------------------------------------------
def gate_tau(monitor) -> float | None:
    """The risk threshold of the gate `monitor` runs, `monitor.gate_cfg.tau`: the rule gate's for a
    RuleMonitor, the checkpoint's own (or its override) for a LearnedMonitor; None without a monitor."""
    if monitor is None:
        return None
    cfg = getattr(monitor, "gate_cfg", None)
    if cfg is None:
        raise TypeError(
            f"{type(monitor).__name__} has no gate_cfg; the video's risk strip draws the threshold "
            "of the monitor's gate from it"
        )
    return float(cfg.tau)


def monitor_reading(monitor) -> tuple[float, int]:
    """(risk or alarm, stage) of world 0 as the monitor last saw it; (nan, -1) when it shows none.
    LearnedMonitor: `risk` (N,) / `stage_probs` (N, 5); RuleMonitor: `out.risk` / `out.stage` (N,)."""
    if monitor is None:
        return math.nan, -1
    probs = getattr(monitor, "stage_probs", None)
    if probs is not None and getattr(monitor, "risk", None) is not None:
        return float(np.asarray(monitor.risk)[0]), int(PREDICTED[int(np.argmax(np.asarray(probs)[0]))])
    out = getattr(monitor, "out", None)
    if out is not None:
        return float(np.asarray(out.risk)[0]), int(np.asarray(out.stage)[0])
    return math.nan, -1


class Filmstrip(Observer):
    """Loop observer of world 0: `frames` [(step, agent (112, 112, 3), wrist (112, 112, 3) uint8)]
    every FRAME_EVERY env steps; `risk` / `stage` (one per env step, `monitor_reading`); `tau`, the
    threshold of the monitor's gate (`gate_tau`; None without a monitor)."""

    def __init__(self, monitor=None):
        self.monitor = monitor
        self.tau = gate_tau(monitor)
        self.frames, self.risk, self.stage, self.t = [], [], [], 0

    def reset(self, env, state) -> None:
        self.frames, self.risk, self.stage, self.t = [], [], [], 0

    def on_step(self, env, state, executed, success, active) -> None:
        if not bool(np.asarray(active)[0]):
            return
        self.t += 1
        risk, stage = monitor_reading(self.monitor)
        self.risk.append(risk)
        self.stage.append(stage)
        if self.t % FRAME_EVERY == 0:
            obs = env.observe(state, images="verifier")
            self.frames.append((self.t, np.asarray(obs["agentview"][0]), np.asarray(obs["wrist"][0])))


# --- drawing -------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class StripBox:
    """Where the strip lies in a frame: its top row and width (px), and the episode's steps (x axis)."""

    top: int
    width: int
    steps: int

    def x(self, step: int) -> int:
        """Env step (1-based) -> column."""
        return int((step - 1) / self.steps * (self.width - 1))

    def y(self, risk: float) -> int:
        """Risk in [0, 1] -> row of the risk plot (1 at its top)."""
        return self.top + int((1 - risk) * (PLOT_HEIGHT - 1))


def draw_strip(draw, box: StripBox, strip: Filmstrip, t: int, trigger_steps: list[int]) -> None:
    """The strip up to env step `t` onto a PIL `ImageDraw`: the threshold line at `strip.tau`, the
    risk curve, the stage band, a tick per trigger fired by `t`, and the current risk / stage."""
    draw.line([(0, box.y(strip.tau)), (box.width, box.y(strip.tau))], fill=THRESHOLD_COLOUR)
    pts = [(box.x(s + 1), box.y(p)) for s, p in enumerate(strip.risk[:t]) if not math.isnan(p)]
    if len(pts) > 1:
        draw.line(pts, fill=RISK_COLOUR, width=LINE_WIDTH)
    band_top = box.top + PLOT_HEIGHT + STRIP_GAP
    for s, st in enumerate(strip.stage[:t]):
        if st >= 0:
            draw.rectangle(
                [box.x(s + 1), band_top, max(box.x(s + 2), box.x(s + 1)), box.top + STRIP_HEIGHT],
                fill=STAGE_COLOURS[st],
            )
    for s in trigger_steps:
        if s <= t:
            draw.line([(box.x(s), box.top), (box.x(s), box.top + PLOT_HEIGHT)], fill=TRIGGER_COLOUR, width=LINE_WIDTH)
    stage = strip.stage[t - 1] if t - 1 < len(strip.stage) else -1
    draw.text(
        (box.width - READOUT_WIDTH, box.top),
        f"risk {strip.risk[t - 1]:.2f}  {Stage(stage).name if stage >= 0 else ''}",
        fill=TEXT_COLOUR,
    )


def draw_frame(strip: Filmstrip, record: dict, title: str, recovery_budget: int, frame: tuple):
    """One GIF frame: `frame` = (step, agent, wrist) views scaled VIDEO_SCALE side by side, the
    caption, and the strip when there is a monitor. -> PIL image (2 * side, side + caption [+ strip])."""
    from PIL import Image, ImageDraw

    t, agent, wrist = frame
    side = VIDEO_SCALE * agent.shape[0]
    has_strip = strip.monitor is not None
    im = Image.new("RGB", (2 * side, side + CAPTION_HEIGHT + (STRIP_HEIGHT if has_strip else 0)), BACKGROUND)
    im.paste(Image.fromarray(agent).resize((side, side), Image.NEAREST), (0, 0))
    im.paste(Image.fromarray(wrist).resize((side, side), Image.NEAREST), (side, 0))
    d = ImageDraw.Draw(im)
    d.text((4, side + 1), _caption(title, t, record["triggers"], recovery_budget), fill=TEXT_COLOUR)
    if has_strip:
        box = StripBox(top=side + CAPTION_HEIGHT, width=2 * side, steps=max(len(strip.risk), 1))
        draw_strip(d, box, strip, t, [g["step"] for g in record["triggers"]])
    return im


def _caption(title: str, t: int, triggers: list[dict], recovery_budget: int) -> str:
    """'TITLE  step T', with '  recovery: STAGE' while a trigger's recovery prompt is in force."""
    live = [g["stage"] for g in triggers if g["step"] <= t < g["step"] + recovery_budget]
    return f"{title}  step {t}" + (f"  recovery: {live[-1]}" if live else "")


def render_gif(strip: Filmstrip, record: dict, title: str, recovery_budget: int, path: str) -> str:
    """Every frame of `strip` (`draw_frame`), FRAME_MS each, looping, to `path`. -> `path`."""
    images = [draw_frame(strip, record, title, recovery_budget, frame) for frame in strip.frames]
    if not images:
        raise ValueError(f"{title}: the episode ended before its first frame (step {FRAME_EVERY})")
    images[0].save(path, save_all=True, append_images=images[1:], duration=FRAME_MS, loop=0, optimize=True)
    return path


# --- replays -------------------------------------------------------------------------------------
def parse_video(spec: str) -> tuple[str, int, str, str, int]:
    """'libero_object:0:rule_prompt:combined:3' -> (suite, task, config, condition, seed)."""
    parts = spec.split(":")
    try:
        suite, task, config, condition, seed = parts
        return suite, int(task), config, condition, int(seed)
    except ValueError:
        raise ValueError(
            f"--video takes suite:task:config:condition:seed like libero_object:0:rule_prompt:combined:3; got {spec!r}"
        ) from None


def replay(folder: str, spec: str, out: str, policy=None, env=None, verifier: str | None = None) -> dict:
    """Re-simulate one stored episode (`parse_video` spec) and write its GIF into folder `out`.
    -> {"path", "matches_store", "record" (the replay's), "stored", "replay_device", "tau" (the
    strip's threshold: the gate of the monitor that ran, None without one)}.
    `policy` / `env`: default the folder's policy and a one-world env; `verifier`: the checkpoint
    where it lies now (default: where the run found it); its hash must be the run's."""
    from eval import run  # the env, policy and loop stack: imported only for a replay

    suite, task, config, condition, seed = parse_video(spec)
    with store_mod.Store.open(folder) as s:
        proto = s.protocol()
        stored = s.records(suite=suite, task=task, config=config, condition=condition, seed=seed)
    if not stored:
        raise ValueError(f"{folder} has no episode {spec}; pick one its store holds (see gate.csv / robustness.csv)")
    verifier = _run_verifier(folder, proto, verifier) if config == "learned_prompt" else None
    policy = policy or run.connect_policy(proto["policy"])
    scenes, inits = proto.get("scenes", "primitive"), proto.get("init_states", "libero")
    env = env or run.get_env(suite, task, 1, scenes=scenes, init_states=inits)
    monitor = run.task_monitor(env, config, verifier)
    strip = Filmstrip(monitor)
    cfg = run.loop_config(proto, suite)
    rec = run.run_batch(
        env,
        policy,
        task,
        [(config, condition, seed)],
        cfg,
        run.perturb_config(proto),
        verifier,
        observers=[strip],
        monitors_by_config={config: monitor},
    )[0]
    path = os.path.join(out, f"video_{suite}_{task}_{config}_{condition}_{seed}.gif")
    render_gif(strip, rec, f"{config_label(config)} | {condition} | seed {seed}", cfg.recovery_budget, path)
    return {
        "path": path,
        "matches_store": same_record(rec, stored[0]),
        "record": rec,
        "stored": stored[0],
        "replay_device": run.device_label(jax.devices()[:1]),
        "tau": strip.tau,
    }


def _run_verifier(folder: str, proto: dict, verifier: str | None) -> str:
    """The checkpoint of `folder`'s run: `verifier`, else where the run found it; ValueError when it
    is missing or its sha256 is not the run's."""
    from eval import run

    verifier = verifier or proto.get("verifier_path")
    if verifier is None or not os.path.exists(verifier):
        raise ValueError(f"the verifier checkpoint of {folder} is not at {verifier}; pass --verifier PATH")
    if run.checkpoint_hash(verifier) != proto["verifier"]["sha256"]:
        raise ValueError(
            f"{verifier} is not the checkpoint {folder} was run with (sha256 differs); "
            "pass --verifier with that checkpoint"
        )
    return verifier


# --- report.md -----------------------------------------------------------------------------------
def videos_markdown(videos: list[dict]) -> str:
    """The Videos section of report.md: each `replay` GIF, its stored record and its replay's."""
    md = [
        "## Videos",
        "",
        "Each episode re-simulated from its seed under this folder's protocol. A replay on another "
        "backend than the run's (a GPU record on a CPU) can take another course: README, Determinism.",
        "",
    ]
    for v in videos:
        name = os.path.basename(v["path"])
        same = (
            "the replay matches the stored record"
            if v["matches_store"]
            else "the replay differs from the stored record"
        )
        md += [
            f"### {name}",
            "",
            f"![{name}]({name})",
            "",
            f"- stored: {_outcome(v['stored'], v['stored'].get('device') or '?')}",
            f"- replay: {_outcome(v['record'], v['replay_device'])}; {same}",
            "",
        ]
    return "\n".join(md)


def _outcome(rec: dict, device: str) -> str:
    """'success at step 81, 1 trigger (step 40, GRASP), on cuda:0' for report.md's Videos section."""
    head = f"success at step {rec['steps']}" if rec["success"] else f"failure after {rec['steps']} steps"
    trig = rec["triggers"] or []
    fired = ", ".join(f"step {t['step']}, {t['stage']}" for t in trig)
    n = f"{len(trig)} trigger{'s' if len(trig) != 1 else ''}" + (f" ({fired})" if trig else "")
    return f"{head}, {n}, on {device}"
