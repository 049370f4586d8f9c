"""Cross-checks against the original LIBERO (the reference, `envs_mjx.reference`).

    python -m envs_mjx.crosscheck --model --suite libero_object [--tasks 0,3] [--init 0] [--out DIR]
    python -m envs_mjx.crosscheck --controller --suite libero_object [--tasks 0] [--steps 40]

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

The port-side checks of issue "LIBERO itself in MJX" (hand, objects, gripper, success and images
along the same action sequences) join this command as the port builds LIBERO's scenes.
"""

from __future__ import annotations

import pathlib
import sys
import tempfile
import time

import numpy as np

from envs_mjx import cli, libero_data, reference

# MJX-Warp's contact and constraint buffers, sized for LIBERO's scenes: ~210 contacts per world at
# an initial state (compound-box objects), and smaller buffers drop contacts silently.
NACONMAX, NJMAX = 256, 1024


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

    mx = mjx.put_model(m, impl="warp")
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
    mx = mjx.put_model(m, impl="warp")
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


def _parser():
    ap = cli.parser(__doc__)
    ap.add_argument("--model", action="store_true", help="the model (passive physics) cross-check")
    ap.add_argument("--controller", action="store_true", help="the OSC_POSE controller cross-check (envs_mjx.osc)")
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
    if args.model == args.controller:
        cli.fail("say which check: --model or --controller")
    with cli.bad_input(ValueError, reference.ReferenceEnvError):
        tasks = [reference.resolve_task(args.suite, t)[0] for t in args.tasks.split(",")]
        for t in tasks:
            reference.resolve_init(args.suite, libero_data.task_order(args.suite)[t], args.init)
        if not 1 <= args.steps <= reference.MAX_ACTIONS:
            raise ValueError(f"--steps must be in 1..{reference.MAX_ACTIONS}, got {args.steps}")
        if not 1 <= args.substeps <= 10_000:
            raise ValueError(f"--substeps must be in 1..10000, got {args.substeps}")
        reference.ensure_venv()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for t in tasks:
            workdir = pathlib.Path(args.out or tmp) / f"{args.suite}_{t}"
            workdir.mkdir(parents=True, exist_ok=True)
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
    cli.emit({"check": "controller" if args.controller else "model", "suite": args.suite, "tasks": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
