"""Cross-checks against the original LIBERO (the reference, `envs_mjx.reference`).

    python -m envs_mjx.crosscheck --scene --suite libero_goal [--tasks 0,3]
    python -m envs_mjx.crosscheck --model --suite libero_object [--tasks 0,3] [--init 0] [--out DIR]
    python -m envs_mjx.crosscheck --controller --suite libero_object [--tasks 0] [--steps 40]

`--scene`: the port's compiled scene (`libero_scene.build`, fixtures placed for openpi's first
episode) against the model the original builds for the same task (`env.seed(7)`, `env.reset()`):
every numeric field of the two `MjModel`s, fixture poses included, asset paths aside (and the few
fields MuJoCo derives at compile time from where a fixture stood before robosuite moved it).

`--model`: the physics of LIBERO's own model in this project's simulators. For each task the
reference builds the model the original builds (`reference.save_model`: robosuite's MJCF with
LIBERO's runtime fixture poses, and a passive run of `--substeps` zero-control 2 ms substeps from
LIBERO's initial state `--init` in MuJoCo 3.x); this loads that model into MuJoCo 4 and into
MJX-Warp (`impl="warp"`, on whatever JAX device is default), replays the same passive substeps
from the same state, and reports per task: the model's size and solver options, the contacts at
the initial state, and max |dqpos| of C MuJoCo 4 against the reference, of MJX-Warp against C
MuJoCo 4, and how far the passive run moved (for scale: the arm sags under gravity with no
control). Prints one line per task, then a JSON line.

`--controller`: robosuite's OSC_POSE and Panda gripper in JAX (`envs_mjx.osc`) against the
original. From LIBERO's initial state `--init`, `--steps` free-space actions
(:func:`free_space_actions`: up first, then smooth random translations and rotations, gripper
open) run in the original (`reference.serve`: model dump + rollout, one env build) and through
`osc.step` on MJX-Warp in the original's own model (`<suite>_<task>.source.xml`); reports per task
the hand (`gripper0_grip_site`) position error against the original's `state_robot0_eef_pos` at
the end of each control step (mean, max [mm]; targets 2 and 5 mm) and the finger qpos error [mm].

`--replay`: `envs_mjx.replay` (osc + `libero_obs` observations, goal test and frames) on the
scene this project compiles (`envs_mjx.libero_scene.build`; LIBERO's assets and robosuite's models
cached: `python -m envs_mjx.libero_data --assets`, `--robot`) against the original along the same
actions. The scene's fixtures are put where the original's env has them
(`libero_predicates.in_reference_frame`; how far, as `fixture_offset`: 0 where
`envs_mjx.libero_place` put them there already), so the figures are the replay's own. Per task:
from `--init-states`' first state `--steps` free-space actions, from its second a reach-grasp-lift of
the task's target (:func:`grasp_rollout`, closed loop on the port, the same actions then sent to
the original); hand error (observed mid-step as LIBERO does, and at the end of the step) [mm],
gripper [mm], objects (untouched: the hand never within 10 cm; touched: listed) [mm, deg], success
agreement, frame RMSE per view at the start and the end [of 255, target 20], and each init's
first frames against the original's of every init (nearest its own?).

    python -m envs_mjx.crosscheck --replay --suite libero_goal --tasks 0,4 --init-states 0:3 --steps 16

`--expert-actions DIR`: the actions a policy executed on the port (``python -m eval.expert --scenes
libero --save-actions DIR`` writes ``DIR/<suite>_<task>_<init>.npy``, wait steps included), replayed
open loop in the original LIBERO from the same initial states with the same fixture poses
(``reference.Drive``: one env per task, reset once per openpi episode, as openpi's eval does).
Per task: how many episodes succeed there (LIBERO's ``check_success`` at any step) and the inits
that did not; target: >= 80% of the expert's episodes.

    python -m envs_mjx.crosscheck --expert-actions runs/expert_actions --suite libero_object [--tasks 0,3]
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys
import tempfile
import time

import numpy as np

from envs_mjx import cli, libero_data, reference

# MJX-Warp's contact and constraint buffers sized for LIBERO's scenes: the replay's.
from envs_mjx.replay import NACONMAX, NJMAX, warp_model  # noqa: E402


def model_check(suite: str, task: int, init: int, substeps: int, workdir: pathlib.Path) -> dict:
    """One task's model cross-check (see the module docstring) -> its figures."""
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    stem = libero_data.task_order(suite)[task]
    reference.save_model(suite, task, workdir, init=init, passive_substeps=substeps)
    m = mujoco.MjModel.from_xml_path(str(workdir / f"{suite}_{task}.source.xml"))
    ref = np.load(workdir / f"{suite}_{task}_init{init}_passive.npz")
    state = libero_data.init_states(suite, stem)[init]
    if state.shape != (1 + m.nq + m.nv,):
        raise ValueError(
            f"{suite} task {task}: initial state has {state.shape[0]} values; the model has 1 + "
            f"{m.nq} + {m.nv}: the joint order differs"
        )
    n = len(ref["qpos"]) - 1
    d = mujoco.MjData(m)
    d.time, d.qpos[:], d.qvel[:] = state[0], state[1 : 1 + m.nq], state[1 + m.nq :]
    mujoco.mj_forward(m, d)
    contacts = int(d.ncon)
    c4 = [d.qpos.copy()]
    for _ in range(n):
        mujoco.mj_step(m, d)
        c4.append(d.qpos.copy())
    c4 = np.stack(c4)

    mx = warp_model(m)
    dx = mjx.make_data(m, impl="warp", naconmax=NACONMAX, njmax=NJMAX)
    dx = dx.replace(
        time=jnp.asarray(state[0]), qpos=jnp.asarray(state[1 : 1 + m.nq]), qvel=jnp.asarray(state[1 + m.nq :])
    )
    run = jax.jit(lambda mx, dx: jax.lax.fori_loop(0, n, lambda _, d: mjx.step(mx, d), dx))
    t0 = time.time()
    warp_q = np.asarray(jax.block_until_ready(run(mx, dx).qpos))
    return {
        "suite": suite,
        "task": task,
        "name": stem,
        "init": init,
        "substeps": n,
        "nq": m.nq,
        "nv": m.nv,
        "ngeom": m.ngeom,
        "nmesh": m.nmesh,
        "ntex": m.ntex,
        "timestep": m.opt.timestep,
        "cone": int(m.opt.cone),
        "impratio": m.opt.impratio,
        "solver": int(m.opt.solver),
        "iterations": m.opt.iterations,
        "contacts_at_init": contacts,
        "passive_max_dqpos": float(np.abs(c4[-1] - c4[0]).max()),
        "mujoco4_vs_reference_max_dqpos": float(np.abs(c4 - ref["qpos"]).max()),
        "warp_vs_mujoco4_max_dqpos": float(np.abs(warp_q - c4[-1]).max()),
        "warp_seconds": round(time.time() - t0, 1),
        "device": str(jax.devices()[0]),
        "mujoco": mujoco.__version__,
    }


#: Issue 53 item 9: hand position error over 40 free-space steps [mm].
HAND_MEAN_MM, HAND_MAX_MM = 2.0, 5.0


def free_space_actions(steps: int = 40, seed: int = 0) -> np.ndarray:
    """(steps, 7) OSC_POSE actions that keep the hand in free space: the first quarter straight up
    (+0.6 z, ~1.3 cm per step in LIBERO), then low-pass-filtered random translations (|a| <= 0.4,
    z >= -0.1 so the hand stays high) and rotations (|a| <= 0.3, i.e. <= 0.15 rad per step), the
    gripper open (-1)."""
    rng = np.random.default_rng(seed)
    raw = rng.uniform(-1.0, 1.0, (steps, 6))
    smooth = np.zeros_like(raw)
    for t in range(steps):  # exponential smoothing: a time constant of ~3 control steps
        smooth[t] = raw[t] if t == 0 else 0.7 * smooth[t - 1] + 0.3 * raw[t]
    smooth /= max(np.abs(smooth).max(), 1e-9)
    actions = np.zeros((steps, 7))
    actions[:, :3] = 0.4 * smooth[:, :3]
    actions[:, 3:6] = 0.3 * smooth[:, 3:]
    actions[:, 2] = np.maximum(actions[:, 2], -0.1)
    actions[: max(steps // 4, 1), :3] = [0.0, 0.0, 0.6]
    actions[:, 6] = -1.0
    return actions


def controller_check(suite: str, task: int, init: int, steps: int, workdir: pathlib.Path, seed: int = 0) -> dict:
    """One task's controller cross-check (see the module docstring) -> its figures."""
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    from envs_mjx import osc

    actions = free_space_actions(steps, seed)
    ref_path = workdir / f"{suite}_{task}_init{init}_controller.npz"
    reference.serve(suite, task, init, actions=actions, out=ref_path, save_xml=workdir, passive_substeps=0)
    ref = np.load(ref_path)
    m = mujoco.MjModel.from_xml_path(str(workdir / f"{suite}_{task}.source.xml"))
    stem = libero_data.task_order(suite)[task]
    state = libero_data.init_states(suite, stem)[init]
    if state.shape != (1 + m.nq + m.nv,):
        raise ValueError(
            f"{suite} task {task}: initial state has {state.shape[0]} values; the model has 1 + {m.nq} + {m.nv}"
        )
    cfg = osc.OSCConfig()
    consts = osc.model_consts(m, cfg)
    mx = warp_model(m)
    dx = mjx.make_data(m, impl="warp", naconmax=NACONMAX, njmax=NJMAX)
    dx = dx.replace(
        time=jnp.asarray(state[0]), qpos=jnp.asarray(state[1 : 1 + m.nq]), qvel=jnp.asarray(state[1 + m.nq :])
    )

    fingers = np.asarray([m.jnt_qposadr[m.joint(n).id] for n in ("gripper0_finger_joint1", "gripper0_finger_joint2")])

    @jax.jit
    def run(dx, actions):
        dx = mjx.forward(mx, dx)
        ctl = osc.libero_reset(cfg, consts, mx, dx)  # LIBERO's controller after set_init_state

        def body(carry, action):
            d, c = carry
            d, c = osc.step(mx, d, c, action, cfg, consts)
            return (d, c), (mjx.forward(mx, d).site_xpos[consts.site], d.qpos[fingers])

        (_, _), (eef, grip) = jax.lax.scan(body, (dx, ctl), actions)
        return dx.site_xpos[consts.site], eef, grip

    t0 = time.time()
    eef0, eef, grip = jax.block_until_ready(run(dx, jnp.asarray(actions, dtype=jnp.float32)))
    port_eef = np.concatenate([np.asarray(eef0)[None], np.asarray(eef)])
    port_grip = np.concatenate([state[1 + fingers][None], np.asarray(grip)])
    hand_mm = 1000 * np.linalg.norm(port_eef - ref["state_robot0_eef_pos"], axis=1)
    grip_mm = 1000 * np.abs(port_grip - ref["state_robot0_gripper_qpos"]).max(axis=1)
    travel = 1000 * np.linalg.norm(ref["state_robot0_eef_pos"][1:] - ref["state_robot0_eef_pos"][:-1], axis=1)
    return {
        "suite": suite,
        "task": task,
        "name": stem,
        "init": init,
        "steps": steps,
        "hand_error_mm_mean": round(float(hand_mm[1:].mean()), 4),
        "hand_error_mm_max": round(float(hand_mm[1:].max()), 4),
        "hand_error_mm_per_step": np.round(hand_mm, 4).tolist(),
        "gripper_error_mm_max": round(float(grip_mm.max()), 5),
        "reference_hand_travel_mm_per_step_mean": round(float(travel.mean()), 2),
        "targets_met": bool(hand_mm[1:].mean() <= HAND_MEAN_MM and hand_mm[1:].max() <= HAND_MAX_MM),
        "warp_seconds": round(time.time() - t0, 1),
        "device": str(jax.devices()[0]),
    }


#: Replay check: an object is "untouched" when the original's hand stays this far from it [m]
#: (its motion is then its own settling: LIBERO's initial states are not at rest).
UNTOUCHED_M = 0.10
#: Replay check: frames per view must be within this RMSE of the original's [of 255].
IMAGE_RMSE_MAX = 20.0
#: Replay check: the grasp sequence's phases [control steps]: above the target, down, close, lift.
GRASP_PHASES = (("above", 12), ("down", 8), ("close", 6), ("lift", 8))
#: Replay check: heights of the grasp's hand targets above the target object's root body [m].
GRASP_HEIGHTS = {"above": 0.12, "down": 0.01, "close": 0.01, "lift": 0.16}


def _grasp_target(scene, obs0: dict) -> str:
    """The grasp's target: the task's first object of interest that moves, else the object
    nearest the hand (horizontally) at the initial state."""
    for name in scene.spec.obj_of_interest:
        if name in scene.objects:
            return name
    hand = np.asarray(obs0["robot0_eef_pos"])
    return min(scene.objects, key=lambda n: float(np.linalg.norm(np.asarray(obs0[f"{n}_pos"])[:2] - hand[:2])))


def grasp_rollout(rp, scene, init_state: np.ndarray) -> tuple[np.ndarray, dict, str]:
    """A reach-grasp-lift of the task's target object (:data:`GRASP_PHASES`), closed loop on the
    port's own observations (action = (target - hand) / 5 cm, clipped to [-1, 1]; zero rotation;
    gripper open, then closed). Returns (actions (T, 7), the port's arrays as ``replay.rollout``
    returns them, the target's name): the port is deterministic, so replaying those actions gives
    the same arrays, and they go to the original unchanged."""
    d, ctl, obs = rp.reset(init_state[None])
    trace = {k: [np.asarray(v[0])] for k, v in obs.items()}
    images = {f"init_{c}_image": np.asarray(v[0]) for c, v in rp.render(d).items()}
    target = _grasp_target(scene, trace)
    anchor = trace[f"{target}_pos"][0].copy()
    actions = []
    for phase, steps in GRASP_PHASES:
        for _ in range(steps):
            hand = trace["robot0_eef_pos"][-1]
            goal = anchor + np.array([0.0, 0.0, GRASP_HEIGHTS[phase]])
            if phase == "lift":
                goal[:2] = hand[:2]
            action = np.zeros(7)
            action[:3] = np.clip((goal - hand) / 0.05, -1.0, 1.0)  # OSC_POSE: 1 = 5 cm per step
            action[6] = 1.0 if phase in ("close", "lift") else -1.0
            actions.append(action)
            d, ctl, obs, d_obs = rp.step(d, ctl, action[None].astype(np.float32))
            for k, v in obs.items():
                trace[k].append(np.asarray(v[0]))
    images |= {f"{c}_image": np.asarray(v[0]) for c, v in rp.render(d_obs).items()}
    return np.stack(actions), {k: np.stack(v) for k, v in trace.items()} | images, target


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)))


def _angle_deg(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Rotation angle between quaternions (..., 4) of either order and sign [deg]."""
    dot = np.abs(np.sum(q1 * q2, axis=-1) / (np.linalg.norm(q1, axis=-1) * np.linalg.norm(q2, axis=-1)))
    return np.degrees(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))


def compare_rollouts(port: dict, ref: dict, objects) -> dict:
    """Figures of one replay against the original's rollout of the same actions (both as the
    reference writes them): hand / gripper / object errors per step, success, frame RMSE."""
    hand = 1000 * np.linalg.norm(port["robot0_eef_pos"] - ref["robot0_eef_pos"], axis=1)
    hand_end = 1000 * np.linalg.norm(port["state_robot0_eef_pos"] - ref["state_robot0_eef_pos"], axis=1)
    hand_deg = _angle_deg(port["robot0_eef_quat"], ref["robot0_eef_quat"])
    grip = 1000 * np.abs(port["robot0_gripper_qpos"] - ref["robot0_gripper_qpos"]).max(axis=1)
    untouched, touched = {}, {}
    for name in objects:
        moved = float(np.linalg.norm(ref[f"{name}_pos"] - ref[f"{name}_pos"][0], axis=1).max())
        clearance = float(np.linalg.norm(ref[f"{name}_pos"] - ref["robot0_eef_pos"], axis=1).min())
        err = 1000 * np.linalg.norm(port[f"{name}_pos"] - ref[f"{name}_pos"], axis=1)
        deg = _angle_deg(port[f"{name}_quat"], ref[f"{name}_quat"])
        row = {
            "pos_mm_max": round(float(err.max()), 4),
            "deg_max": round(float(deg.max()), 4),
            "moved_mm": round(1000 * moved, 2),
        }
        (untouched if clearance > UNTOUCHED_M else touched)[name] = row
    out = {
        "steps": len(hand) - 1,
        "hand_mm_mean": round(float(hand[1:].mean()), 4),
        "hand_mm_max": round(float(hand.max()), 4),
        "hand_mm_per_step": np.round(hand, 4).tolist(),
        "hand_end_of_step_mm_max": round(float(hand_end.max()), 4),
        "hand_deg_max": round(float(hand_deg.max()), 4),
        "gripper_mm_max": round(float(grip.max()), 5),
        "untouched_pos_mm_max": round(max((r["pos_mm_max"] for r in untouched.values()), default=0.0), 4),
        "untouched_deg_max": round(max((r["deg_max"] for r in untouched.values()), default=0.0), 4),
        "touched": touched,
        "reference_success": bool(ref["success"][-1]),
        "success_agree": None if "success" not in port else float(np.mean(port["success"] == ref["success"])),
    }
    for view in ("agentview", "robot0_eye_in_hand"):
        if f"init_{view}_image" in port:
            out[f"rmse_init_{view}"] = round(_rmse(port[f"init_{view}_image"], ref[f"init_{view}_image"]), 2)
            out[f"rmse_end_{view}"] = round(_rmse(port[f"{view}_image"], ref[f"{view}_image"]), 2)
    return out


def replay_check(suite: str, task: int, inits: tuple[int, ...], steps: int, workdir: pathlib.Path) -> dict:
    """One task's replay cross-check (``envs_mjx.replay`` against the original): from ``inits[0]``
    :func:`free_space_actions` (``steps``), from ``inits[1 % n]`` :func:`grasp_rollout`, each
    compared with :func:`compare_rollouts`; and the initial frames of every init in ``inits`` against
    the original's of every init (RMSE matrix per view: a port frame must be nearest the original's
    frame of its own state)."""
    from envs_mjx import libero_predicates, replay

    scene = replay._scene(suite, task)
    model, offset = libero_predicates.in_reference_frame(scene.model, suite, task)
    scene = dataclasses.replace(scene, model=model)
    states = libero_data.init_states(suite, scene.stem)
    rp = replay.Replay(scene.model, scene.objects, spec=scene.spec)
    t0 = time.time()
    refs: dict[int, dict] = {}

    def original(init: int, actions: np.ndarray, tag: str) -> dict:
        path = workdir / f"{suite}_{task}_init{init}_{tag}.npz"
        reference.serve(suite, task, init, actions=actions, out=path, passive_substeps=0)
        ref = dict(np.load(path))
        refs.setdefault(init, ref)
        return ref

    rows = {}
    free = free_space_actions(steps)
    port = replay.rollout(rp, states[inits[0]], free)
    rows["free_space"] = {"init": inits[0], **compare_rollouts(port, original(inits[0], free, "free"), scene.objects)}
    g_init = inits[1 % len(inits)]
    actions, port, target = grasp_rollout(rp, scene, states[g_init])
    ref = original(g_init, actions, "grasp")
    rows["grasp"] = {"init": g_init, "target": target, **compare_rollouts(port, ref, scene.objects)}
    zero = np.zeros((1, 7))
    matrix = {v: np.zeros((len(inits), len(inits))) for v in ("agentview", "robot0_eye_in_hand")}
    for init in inits:
        if init not in refs:
            original(init, zero, "still")
    for i, init in enumerate(inits):
        frames = {c: np.asarray(v[0]) for c, v in rp.render(rp.reset(states[init][None])[0]).items()}
        for view, m in matrix.items():
            for j, other in enumerate(inits):
                m[i, j] = _rmse(frames[view], refs[other][f"init_{view}_image"])
    nearest = {v: bool(all(np.argmin(m[i]) == i for i in range(len(inits)))) for v, m in matrix.items()}
    return {
        "suite": suite,
        "task": task,
        "name": scene.stem,
        "fixture_offset": offset,
        **rows,
        "init_frames": {
            "inits": list(inits),
            **{f"rmse_{v}": np.round(m, 2).tolist() for v, m in matrix.items()},
            **{f"nearest_own_{v}": nearest[v] for v in matrix},
            **{
                f"margin_{v}": round(float(min(np.min(np.delete(m[i], i)) / m[i, i] for i in range(len(inits)))), 2)
                for v, m in matrix.items()
            },
        },
        "targets_met": bool(
            all(nearest.values())
            and all(
                r[k] <= IMAGE_RMSE_MAX for r in rows.values() for k in r if isinstance(k, str) and k.startswith("rmse_")
            )
        ),
        "seconds": round(time.time() - t0, 1),
    }


def _replay_line(r: dict) -> str:
    """One task's replay figures in one line."""
    parts = [f"{r['suite']} task {r['task']}:"]
    for kind in ("free_space", "grasp"):
        x = r[kind]
        parts.append(
            f"{kind} (init {x['init']}, {x['steps']} steps) hand {x['hand_mm_mean']:.4f}/{x['hand_mm_max']:.4f} mm, "
            f"gripper {x['gripper_mm_max']:.3f} mm, untouched objects {x['untouched_pos_mm_max']:.3f} mm, "
            f"RMSE agentview {x['rmse_init_agentview']}/{x['rmse_end_agentview']}, wrist "
            f"{x['rmse_init_robot0_eye_in_hand']}/{x['rmse_end_robot0_eye_in_hand']};"
        )
    f = r["init_frames"]
    parts.append(f"own init nearest: {f['nearest_own_agentview']}/{f['nearest_own_robot0_eye_in_hand']};")
    moved = r["fixture_offset"]
    parts.append(f"fixtures moved to the original's by {moved['pos_m'] * 1000:.3g} mm / {moved['deg']:.3g} deg")
    return " ".join(parts)


#: Open-loop replays of the port expert's actions that must succeed in the original.
EXPERT_REPLAY_MIN = 0.8


def expert_action_files(suite: str, task: int, folder: pathlib.Path) -> dict[int, pathlib.Path]:
    """{init: path} of ``folder/<suite>_<task>_<init>.npy``."""
    out = {}
    for path in sorted(folder.glob(f"{suite}_{task}_*.npy")):
        init = path.stem.rsplit("_", 1)[1]
        if init.isdigit():
            out[int(init)] = path
    return dict(sorted(out.items()))


def expert_actions_check(suite: str, task: int, folder: pathlib.Path, inits: tuple[int, ...] | None = None) -> dict:
    """Replays ``folder/<suite>_<task>_<init>.npy`` open loop in the original (module docstring)."""
    files = {i: reference.load_actions(p) for i, p in expert_action_files(suite, task, folder).items()}
    if inits is not None:
        files = {i: a for i, a in files.items() if i in inits}
    if not files:
        raise ValueError(f"{folder}: no {suite}_{task}_<init>.npy files for inits {inits}")
    success, steps = {}, {}
    t0 = time.time()
    with reference.Drive(suite, task) as ref:
        for episode in range(max(files) + 1):  # every reset, to draw each episode's fixture poses
            ok, _ = ref.reset(episode)
            if episode not in files:
                continue
            first = None
            for t, action in enumerate(files[episode]):
                ok, _ = ref.step(action)
                if ok and first is None:
                    first = t + 1
            success[episode], steps[episode] = first is not None, first
    rate = float(np.mean(list(success.values())))
    return {
        "task": task,
        "episodes": len(files),
        "success_in_original": rate,
        "failed_inits": [i for i, ok in success.items() if not ok],
        "first_success_step": steps,
        "target": EXPERT_REPLAY_MIN,
        "seconds": round(time.time() - t0, 1),
    }


def scene_check(suite: str, task: int, workdir: pathlib.Path) -> dict:
    """The compiled scene (``libero_scene.build``, openpi's episode 0) against the model the
    original builds (``reference.serve(save_xml=...)``'s source MJCF, seed 7, one reset): every
    numeric field, fixture poses included, paths aside (``libero_scene.model_differences``)."""
    import mujoco

    from envs_mjx import libero_scene

    reference.serve(suite, task, 0, save_xml=workdir, passive_substeps=0)
    original = mujoco.MjModel.from_xml_path(str(workdir / f"{suite}_{task}.source.xml"))
    scene = libero_scene.build(suite, task)
    ignore = libero_scene.PATH_FIELDS | libero_scene.STALE_AFTER_PLACEMENT
    diffs = libero_scene.model_differences(scene.model, original, ignore=ignore, atol=SCENE_ATOL)
    m = scene.model
    return {
        "suite": suite,
        "task": task,
        "name": scene.stem,
        "nq": m.nq,
        "nbody": m.nbody,
        "ngeom": m.ngeom,
        "nmesh": m.nmesh,
        "fixtures": list(scene.fixtures),
        "differences": {k: (v if isinstance(v, (str, dict)) else float(v)) for k, v in diffs.items()},
        "identical": not diffs,
    }


#: Scene check: float noise allowed in fields the compiler derives from where fixtures stood when
#: compiled (``dof_M0``, ``body_invweight0``: ~1e-15).
SCENE_ATOL = 1e-12


def _parser():
    ap = cli.parser(__doc__)
    ap.add_argument("--scene", action="store_true", help="the compiled scene against the original's model")
    ap.add_argument("--model", action="store_true", help="the model (passive physics) cross-check")
    ap.add_argument("--controller", action="store_true", help="the OSC_POSE controller cross-check (envs_mjx.osc)")
    ap.add_argument("--replay", action="store_true", help="the replay cross-check (envs_mjx.replay, libero_obs)")
    ap.add_argument(
        "--expert-actions", default=None, metavar="DIR", help="replay the port's saved actions in the original"
    )
    ap.add_argument(
        "--init-states",
        "--inits",
        dest="inits",
        default=None,
        help="LIBERO initial states, A:B or 0,3,7. --replay (default 0:4): first free space, second grasp, "
        "all frames; --expert-actions (default: every saved file): the episodes to replay",
    )
    ap.add_argument("--steps", type=int, default=40, help="control steps of the controller check (default 40)")
    ap.add_argument("--suite", required=True, choices=libero_data.SUITES)
    ap.add_argument("--tasks", default="0", help="comma-separated task indices (default 0)")
    ap.add_argument("--init", type=int, default=0, help="LIBERO initial state index (default 0)")
    ap.add_argument("--substeps", type=int, default=reference.PASSIVE_SUBSTEPS, help="2 ms substeps of free physics")
    ap.add_argument("--out", default=None, help="keep the reference's files here (default: a temporary folder)")
    return ap


@cli.command
def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.scene + args.model + args.controller + args.replay + (args.expert_actions is not None) != 1:
        cli.fail("say which check: --scene, --model, --controller, --replay or --expert-actions DIR")
    with cli.bad_input(ValueError, FileNotFoundError, reference.ReferenceEnvError):
        tasks = [reference.resolve_task(args.suite, t)[0] for t in args.tasks.split(",")]
        for t in tasks:
            reference.resolve_init(args.suite, libero_data.task_order(args.suite)[t], args.init)
        if not 1 <= args.steps <= reference.MAX_ACTIONS:
            raise ValueError(f"--steps must be in 1..{reference.MAX_ACTIONS}, got {args.steps}")
        if not 1 <= args.substeps <= 10_000:
            raise ValueError(f"--substeps must be in 1..10000, got {args.substeps}")
        inits = ()
        if args.replay:
            inits = libero_data.parse_inits(args.inits or "0:4")
        elif args.expert_actions is not None and args.inits is not None:
            inits = libero_data.parse_inits(args.inits)
        if args.expert_actions is not None:
            folder = pathlib.Path(args.expert_actions)
            if not folder.is_dir():
                raise ValueError(f"--expert-actions {folder}: not a folder")
            for t in tasks:
                if not expert_action_files(args.suite, t, folder):
                    raise ValueError(
                        f"--expert-actions {folder}: no {args.suite}_{t}_<init>.npy files; write them with python -m "
                        f"eval.expert --scenes libero --suite {args.suite} --tasks {t} --save-actions {folder}"
                    )
        for t in tasks:
            for i in inits:
                reference.resolve_init(args.suite, libero_data.task_order(args.suite)[t], i)
        if args.replay or args.scene:
            from envs_mjx import replay

            replay.check_assets(args.suite, tasks[0])  # one cache for every task
        reference.ensure_venv()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for t in tasks:
            workdir = pathlib.Path(args.out or tmp) / f"{args.suite}_{t}"
            workdir.mkdir(parents=True, exist_ok=True)
            if args.expert_actions is not None:
                with cli.bad_input(ValueError):
                    r = expert_actions_check(args.suite, t, pathlib.Path(args.expert_actions), inits or None)
                rows.append(r)
                print(
                    f"{args.suite} task {t}: {r['success_in_original']:.0%} of {r['episodes']} episodes succeed in the "
                    f"original (target {EXPERT_REPLAY_MIN:.0%}); failed inits {r['failed_inits']}",
                    flush=True,
                )
                continue
            if args.scene:
                r = scene_check(args.suite, t, workdir)
                rows.append(r)
                verdict = "identical" if r["identical"] else f"differs in {', '.join(r['differences'])}"
                print(
                    f"{args.suite} task {t}: {r['nbody']} bodies, {r['ngeom']} geoms, nq {r['nq']}: {verdict}",
                    flush=True,
                )
                continue
            if args.replay:
                r = replay_check(args.suite, t, inits, args.steps, workdir)
                rows.append(r)
                print(_replay_line(r), flush=True)
                continue
            if args.controller:
                r = controller_check(args.suite, t, args.init, args.steps, workdir)
                rows.append(r)
                print(
                    f"{args.suite} task {t}: hand error {r['hand_error_mm_mean']:.4f} mm mean, "
                    f"{r['hand_error_mm_max']:.4f} mm max over {r['steps']} steps (targets {HAND_MEAN_MM}, "
                    f"{HAND_MAX_MM}); gripper {r['gripper_error_mm_max']:.3f} mm max",
                    flush=True,
                )
                continue
            r = model_check(args.suite, t, args.init, args.substeps, workdir)
            rows.append(r)
            print(
                f"{args.suite} task {t}: nq {r['nq']}, {r['ngeom']} geoms, {r['contacts_at_init']} contacts; "
                f"max |dqpos| MuJoCo 4 vs reference {r['mujoco4_vs_reference_max_dqpos']:.1e}, MJX-Warp vs "
                f"MuJoCo 4 {r['warp_vs_mujoco4_max_dqpos']:.1e} (passive motion {r['passive_max_dqpos']:.2f})",
                flush=True,
            )
    check = (
        "scene" if args.scene else "replay" if args.replay else "controller" if args.controller
        else "expert_actions" if args.expert_actions is not None else "model"
    )  # fmt: skip
    cli.emit({"check": check, "suite": args.suite, "tasks": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
