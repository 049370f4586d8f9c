"""Replays LIBERO actions on the port and writes what LIBERO's env would have returned.

    python -m envs_mjx.replay --suite libero_object --task 0 --init 0 --actions A.npy --out R.npz

From LIBERO's initial state ``--init`` of the task, exactly as LIBERO's ``env.set_init_state``
leaves it (``mj_forward`` of the state, robosuite's controller still holding its view of the arm
from ``env.reset``: ``osc.libero_reset``; no wait steps), applies the (T, 7) OSC_POSE actions with
``envs_mjx.osc`` on MJX-Warp and writes (``.npz``; row 0 is the initial state, row t + 1 follows
action t), under the names of ``envs_mjx.reference`` (the original's arrays):

    robot0_eef_pos (T+1, 3) [m, world], robot0_eef_quat (T+1, 4) [xyzw], robot0_gripper_qpos
        (T+1, 2) [m], robot0_joint_pos (T+1, 7) [rad], <object>_pos (T+1, 3), <object>_quat (T+1, 4)
        for every object as LIBERO names it: LIBERO's observations as ``env.step`` returns them;
    state_<observation>: the same from the state at the end of each step;
    state (T+1, 1 + nq + nv): the flattened ``[time, qpos, qvel]`` at the end of each step;
    success (T+1,) bool: LIBERO's goal test (``envs_mjx.libero_predicates``) on the end-of-step state;
    openpi_state (T+1, 8): openpi's ``observation/state`` from the observations;
    init_agentview_image, init_robot0_eye_in_hand_image (256, 256, 3) uint8: the initial frames;
    agentview_image, robot0_eye_in_hand_image: the frames the last step observes;
    actions (T, 7), language () str.
    Frames are in LIBERO's raw orientation (bottom row first; ``libero_obs.upright`` flips them).

Which state LIBERO observes: robosuite samples its observables inside ``env.step``'s 25 substeps,
right after the 24th ``mj_step``, so positions read from ``qpos`` are those after 24 integrations
and poses (hand, objects, camera frames) the kinematics of qpos after 23 (``mj_step`` leaves poses
one integration behind). The replay runs the same 25 substeps (``osc.step`` for the goal and 24,
then one ``osc.control`` substep) and observes and renders the data the 24th ``mjx.step`` left,
which holds exactly that. The goal test reads the data the 25th left, as LIBERO's
``check_success`` does (no ``forward`` in between).

The scene is LIBERO's own, compiled here from LIBERO's assets and robosuite's models
(``envs_mjx.libero_scene.build``: the original's model, its fixtures where the original's
``env.seed(7)`` + ``env.reset()`` puts them); both must be cached: ``python -m
envs_mjx.libero_data --assets`` and ``--robot`` (~550 MB).

Prints one JSON line: suite, task, task_index, init, steps, language, objects, success (last
row), first_success_step, out, and seconds (compile, per step). CPU by default (one world; the
first compile of a LIBERO scene takes ~30-60 s on CPU). Exit 2 for bad input: an unknown suite,
task or init, an actions file that is not a .npy of (T, 7) finite floats (T <= 1000), an --out
not ending in .npz, LIBERO's assets or robosuite's models not cached.
"""

from __future__ import annotations

import pathlib
import sys
import time

import numpy as np

from envs_mjx import cli, libero_data, reference

#: MJX-Warp's contact buffer per world and constraint rows per world, sized for LIBERO's scenes
#: (~210 contacts at an initial state of a compound-box object scene; smaller buffers drop contacts).
NACONMAX, NJMAX = 256, 1024
#: How MJX-Warp finds box-box contacts (LIBERO's objects are compounds of boxes): "primitive", its
#: analytic box-box clipping, which gives each touching pair the contact polygon's corners (up to 8)
#: as C MuJoCo's mjc_BoxBox does; "convex", its default GJK/EPA, one or two points per pair.
BOX_BOX = ("primitive", "convex")
#: What to run when LIBERO's assets or robosuite's models are not in the cache.
FETCH_ASSETS = "python -m envs_mjx.libero_data --assets and python -m envs_mjx.libero_data --robot"


def warp_model(m, box_box: str = "primitive"):
    """LIBERO's model on MJX-Warp (`mjx.put_model(m, impl="warp")`), box-box contacts as `box_box`
    says (`BOX_BOX`; `m` itself is left as it was). "primitive" is what C MuJoCo, and so the
    original LIBERO, computes: with "convex", a bowl dropped onto LIBERO-Spatial task 5's ramekin
    meets it with half of C MuJoCo's contact points and bounces off another way (8.8e-2 apart in
    qpos after 250 substeps from LIBERO's initial state 0, against 3.6e-5 with "primitive"; MJX-Warp
    selects its box-box routine by MuJoCo's NATIVECCD disable flag, which it otherwise ignores)."""
    import mujoco
    from mujoco import mjx

    if box_box not in BOX_BOX:
        raise ValueError(f"box_box {box_box!r}; choose from {', '.join(BOX_BOX)}")
    flags = m.opt.disableflags
    if box_box == "primitive":
        m.opt.disableflags = flags | mujoco.mjtDisableBit.mjDSBL_NATIVECCD
    try:
        return mjx.put_model(m, impl="warp")
    finally:
        m.opt.disableflags = flags


def _scene(suite: str, task: int):
    """LIBERO's compiled scene of ``suite`` task ``task`` (``envs_mjx.libero_scene.LiberoScene``:
    .model with the fixtures where openpi's episode 0 has them, as the original's env has them
    after ``env.seed(7)`` and one ``env.reset()``; .objects, .language, .stem, .spec).

    The one place the replay's scene comes from. Raises FileNotFoundError, saying what to fetch,
    when LIBERO's assets or robosuite's models are not cached (``libero_scene.build`` would
    download them, ~550 MB, unasked).
    """
    from envs_mjx import libero_scene

    check_assets(suite, task)
    return libero_scene.build(suite, task)


def assets_available() -> bool:
    """Whether :func:`_scene` can build a scene without downloading: LIBERO's assets and
    robosuite's models are in the cache (or where their env variables point)."""
    return libero_data.available(libero_data.ASSETS) and libero_data.available(libero_data.ROBOT)


def check_assets(suite: str, task: int) -> None:
    """FileNotFoundError saying what to fetch unless :func:`assets_available`."""
    if not assets_available():
        raise FileNotFoundError(
            f"{suite} task {task}: LIBERO's assets or robosuite's robot models are not cached; fetch "
            f"them with {FETCH_ASSETS} (~550 MB)"
        )


def _success_hook(model, spec):
    """``data -> (N,) bool``: LIBERO's goal test (``envs_mjx.libero_predicates``) on batched data,
    or None where that module is absent (the replay then writes no ``success``)."""
    try:
        from envs_mjx import libero_predicates
    except ImportError:
        return None
    return libero_predicates.build(model, spec).success


class Replay:
    """The port of one LIBERO scene, stepped as LIBERO's ``env.step`` (see the module docstring),
    over ``nworld`` worlds; compiled once, on first use.

        rp = Replay(scene.model, scene.objects)
        d, ctl, obs = rp.reset(init_states)              # (N, 1 + nq + nv)
        d, ctl, obs, d_obs = rp.step(d, ctl, actions)    # (N, 7): obs observed mid-step
        frames = rp.render(d_obs)                        # {camera: (N, 256, 256, 3) uint8}

    ``obs`` holds LIBERO's observations (``libero_obs.observe``) plus ``state_*`` (end of step),
    ``state`` (N, 1 + nq + nv) and, with a goal test, ``success`` (N,).
    """

    def __init__(self, model, objects, nworld: int = 1, spec=None, render: bool = True, osc_cfg=None, obs_cfg=None):
        import jax

        from envs_mjx import libero_obs, osc

        self.model, self.nworld = model, nworld
        self.osc_cfg = osc_cfg or osc.OSCConfig()
        self.obs_cfg = obs_cfg or libero_obs.ObsConfig()
        self.consts = osc.model_consts(model, self.osc_cfg)
        self.tables = libero_obs.tables(model, objects, self.obs_cfg)
        self.mx = warp_model(model)
        self._success = _success_hook(model, spec) if spec is not None else None
        self.renderer = libero_obs.Renderer(model, nworld, self.obs_cfg) if render else None
        self._reset = jax.jit(self._reset_fn)
        self._step = jax.jit(self._step_fn)

    # --- pure functions (batched over worlds) ------------------------------------------------
    def _observe(self, d_obs, d_end):
        import jax
        import jax.numpy as jnp
        from mujoco import mjx

        from envs_mjx import libero_obs

        obs = libero_obs.observe(self.tables, d_obs)
        obs["openpi_state"] = libero_obs.openpi_state(obs)
        fresh = jax.vmap(lambda d: mjx.forward(self.mx, d))(d_end)
        obs |= {f"state_{k}": v for k, v in libero_obs.observe(self.tables, fresh).items()}
        obs["state"] = jnp.concatenate([d_end.time[:, None], d_end.qpos, d_end.qvel], axis=-1)
        if self._success is not None:
            obs["success"] = self._success(d_end)
        return obs

    def _reset_fn(self, init_states):
        import jax
        import jax.numpy as jnp
        from mujoco import mjx

        from envs_mjx import osc

        m = self.model
        d = jax.vmap(lambda _: mjx.make_data(m, impl="warp", naconmax=NACONMAX * self.nworld, njmax=NJMAX))(
            jnp.arange(self.nworld)
        )
        s = init_states.astype(d.qpos.dtype)
        d = d.replace(time=s[:, 0], qpos=s[:, 1 : 1 + m.nq], qvel=s[:, 1 + m.nq : 1 + m.nq + m.nv])
        d = jax.vmap(lambda d: mjx.forward(self.mx, d))(d)  # set_init_state's sim.forward()
        ctl = jax.vmap(lambda d: osc.libero_reset(self.osc_cfg, self.consts, self.mx, d))(d)
        return d, ctl, self._observe(d, d)

    def _step_fn(self, d, ctl, actions):
        import jax

        from envs_mjx import osc

        cfg, consts, mx = self.osc_cfg, self.consts, self.mx
        one = lambda d, ctl, action: osc.libero_step(mx, d, ctl, action, cfg, consts)
        d_end, ctl, d_obs = jax.vmap(one)(d, ctl, actions.astype(d.qpos.dtype))
        return d_end, ctl, self._observe(d_obs, d_end), d_obs

    # --- host API ----------------------------------------------------------------------------
    def reset(self, init_states: np.ndarray):
        """(data, controller state, observations) as ``set_init_state`` leaves LIBERO."""
        init_states = np.asarray(init_states)
        expected = (self.nworld, 1 + self.model.nq + self.model.nv)
        if init_states.shape != expected:
            raise ValueError(f"initial states have shape {init_states.shape}; expected {expected} (N, 1 + nq + nv)")
        return self._reset(init_states)

    def step(self, d, ctl, actions):
        """One ``env.step`` of every world: (data at the end, controller, observations, data observed)."""
        return self._step(d, ctl, actions)

    def render(self, d) -> dict:
        if self.renderer is None:
            raise ValueError("this Replay was made with render=False")
        return self.renderer(self.mx, d)


def rollout(rp: Replay, init_state: np.ndarray, actions: np.ndarray, render: bool = True) -> dict[str, np.ndarray]:
    """One world's replay: the arrays of the module docstring (without actions / language), NumPy."""
    import jax

    d, ctl, obs = rp.reset(init_state[None])
    trace = {k: [np.asarray(v[0])] for k, v in obs.items()}
    images = {}
    if render:
        images |= {f"init_{c}_image": np.asarray(v[0]) for c, v in rp.render(d).items()}
    d_obs = d
    for action in np.asarray(actions, dtype=np.float32):
        d, ctl, obs, d_obs = rp.step(d, ctl, action[None])
        for k, v in obs.items():
            trace[k].append(np.asarray(v[0]))
    jax.block_until_ready(d.qpos)
    if render:
        images |= {f"{c}_image": np.asarray(v[0]) for c, v in rp.render(d_obs).items()}
    arrays = {k: np.stack(v) for k, v in trace.items()}
    if "success" in arrays:
        arrays["success"] = arrays["success"].astype(bool)
    return arrays | images


def _parser():
    ap = cli.parser(__doc__)
    ap.add_argument("--suite", required=True, help=f"one of {', '.join(libero_data.SUITES)}")
    ap.add_argument("--task", required=True, help="task index in LIBERO's order, or its BDDL stem")
    ap.add_argument("--init", type=int, default=0, help="LIBERO initial state index (default 0)")
    ap.add_argument("--actions", required=True, help=".npy of (T, 7) OSC_POSE actions (np.save)")
    ap.add_argument("--out", required=True, help="output .npz")
    ap.add_argument("--no-images", action="store_true", help="skip the four frames (rendering is slow on CPU)")
    return ap


def check_args(suite: str, task: str, init: int, actions: str, out: str) -> tuple[int, str, np.ndarray, pathlib.Path]:
    """(task index, stem, actions (T, 7), out path) if the request is valid, else ValueError /
    FileNotFoundError saying what to pass."""
    if suite not in libero_data.SUITES:
        raise ValueError(f"--suite {suite!r}: pass one of {', '.join(libero_data.SUITES)}")
    index, stem = reference.resolve_task(suite, task)
    reference.resolve_init(suite, stem, init)
    out_path = reference.check_out(out)
    if not out_path.parent.is_dir():
        raise FileNotFoundError(f"--out {out}: folder {out_path.parent} does not exist; create it or pass another")
    loaded = reference.load_actions(actions)
    check_assets(suite, index)
    return index, stem, loaded, out_path


@cli.command
def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    with cli.bad_input():
        index, stem, actions, out = check_args(args.suite, args.task, args.init, args.actions, args.out)
        init_state = libero_data.init_states(args.suite, stem)[args.init]
    scene = _scene(args.suite, index)
    t0 = time.time()
    rp = Replay(scene.model, scene.objects, spec=scene.spec, render=not args.no_images)
    arrays = rollout(rp, init_state, actions, render=not args.no_images)
    seconds = time.time() - t0
    arrays["actions"] = actions
    arrays["language"] = np.array(scene.language)
    tmp = out.with_name(out.name + ".partial.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(out)
    success = arrays.get("success")
    cli.emit({
        "suite": args.suite,
        "task": stem,
        "task_index": index,
        "init": args.init,
        "steps": len(actions),
        "language": scene.language,
        "objects": list(scene.objects),
        "success": None if success is None else bool(success[-1]),
        "first_success_step": None if success is None or not success.any() else int(np.argmax(success)),
        "out": str(out),
        "seconds": round(seconds, 1),
    })  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
