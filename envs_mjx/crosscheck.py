"""Cross-checks against the original LIBERO (the reference, `envs_mjx.reference`).

    python -m envs_mjx.crosscheck --model --suite libero_object [--tasks 0,3] [--init 0] [--out DIR]

`--model`: the physics of LIBERO's own model in this project's simulators. For each task the
reference builds the model the original builds (`reference.save_model`: robosuite's MJCF with
LIBERO's runtime fixture poses, and a passive run of `--substeps` zero-control 2 ms substeps from
LIBERO's initial state `--init` in MuJoCo 3.x); this loads that model into MuJoCo 4 and into
MJX-Warp (`impl="warp"`, on whatever JAX device is default), replays the same passive substeps
from the same state, and reports per task: the model's size and solver options, the contacts at
the initial state, and max |dqpos| of C MuJoCo 4 against the reference, of MJX-Warp against C
MuJoCo 4, and how far the passive run moved (for scale: the arm sags under gravity with no
control). Prints one line per task, then a JSON line.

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


def _parser():
    ap = cli.parser(__doc__)
    ap.add_argument("--model", action="store_true", help="the model cross-check (the one there is so far)")
    ap.add_argument("--suite", required=True, choices=libero_data.SUITES)
    ap.add_argument("--tasks", default="0", help="comma-separated task indices (default 0)")
    ap.add_argument("--init", type=int, default=0, help="LIBERO initial state index (default 0)")
    ap.add_argument("--substeps", type=int, default=reference.PASSIVE_SUBSTEPS, help="2 ms substeps of free physics")
    ap.add_argument("--out", default=None, help="keep the reference's files here (default: a temporary folder)")
    return ap


@cli.command
def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if not args.model:
        cli.fail("say which check: --model")
    with cli.bad_input(ValueError, reference.ReferenceEnvError):
        tasks = [reference.resolve_task(args.suite, t)[0] for t in args.tasks.split(",")]
        for t in tasks:
            reference.resolve_init(args.suite, libero_data.task_order(args.suite)[t], args.init)
        if not 1 <= args.substeps <= 10_000:
            raise ValueError(f"--substeps must be in 1..10000, got {args.substeps}")
        reference.ensure_venv()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for t in tasks:
            workdir = pathlib.Path(args.out or tmp) / f"{args.suite}_{t}"
            workdir.mkdir(parents=True, exist_ok=True)
            r = model_check(args.suite, t, args.init, args.substeps, workdir)
            rows.append(r)
            print(
                f"{args.suite} task {t}: nq {r['nq']}, {r['ngeom']} geoms, {r['contacts_at_init']} contacts; "
                f"max |dqpos| MuJoCo 4 vs reference {r['mujoco4_vs_reference_max_dqpos']:.1e}, MJX-Warp vs "
                f"MuJoCo 4 {r['warp_vs_mujoco4_max_dqpos']:.1e} (passive motion {r['passive_max_dqpos']:.2f})",
                flush=True,
            )
    cli.emit({"check": "model", "suite": args.suite, "tasks": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
