"""Warp's CUDA kernels for the suites' envs, compiled ahead of time on any machine (no GPU needed).

    python -m envs_mjx.precompile                          # both suites, every task, for sm_90 (H100, H200)
    python -m envs_mjx.precompile --suites libero_object --tasks 0,3 --arch 80 --cache-dir /image/warp-cache
    python -m envs_mjx.precompile --scenes libero --suites libero_object,libero_goal   # LIBERO's own scenes

MJX's Warp backend builds its kernels for each model on first use and keeps them in Warp's kernel
cache (`~/.cache/warp/<version>`, or `WARP_CACHE_PATH`); on a fresh GPU machine that takes about
four minutes before the first env step. This command builds each task's env on the local CPU,
resets, steps and renders it (so Warp creates every module the GPU run will load: physics and
both cameras at `--res`), and compiles each module with Warp's NVRTC for the target GPU into the
cache (`warp.compile_aot_module`). Copy the cache folder to the GPU machine (or bake it into an
image) and its first run loads those kernels instead of compiling them; Warp's log then says
`(cached)` for each module found, `(compiled)` for the others.

`--scenes` picks the env: `primitive` (the default) the stand-in scenes of `envs_mjx.env.Env`,
LIBERO-Object and -Spatial; `libero` LIBERO's own scenes through `envs_mjx.libero_env.LiberoEnv`
(LIBERO-Object by default; -Spatial and -Goal too; LIBERO's assets must be cached), each reset on
episodes 0 and 1, stepped once, tested for success (`env.success`) and rendered at `--res`. One
module of those scenes is not covered: with elliptic cones MJX-Warp builds its Newton solver's
`_JTDACJ_sparse` kernel for the device (32 threads per group on a GPU, 1 on a CPU), so the GPU
still compiles that one (a few seconds).

Both output formats Warp may choose on the GPU are written (`--format both`): CUBIN for `--arch`
and PTX for min(arch, Warp's default PTX arch) (Warp picks PTX when the driver is at least as
new as its bundled toolkit, else CUBIN); `--format cubin` or `ptx` halves the cache where the
GPU machine's choice is known. A module's cache key is a hash of its source and its block size: the
block sizes that launches ask for are recorded here (a CPU runs every launch with a block of 1)
and each variant is compiled too. Each task runs here in a fresh process, so the keys match a GPU
process that builds the same task's env fresh, as an `eval.run --shard` process of one task does;
modules that change as a process goes on to another task still compile on the GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from envs_mjx import cli, images, suites

DEFAULT_ARCH = 90  # H100 and H200
RENDER_RES = (images.VERIFIER_RES, images.POLICY_RENDER)  # the verifier's views, the policy cameras


def touch_task(suite: str, task: int, res=RENDER_RES) -> None:
    """Build `suite` task `task` on the CPU with 2 worlds, reset, step and render at each `res`,
    so that Warp creates (and loads for the CPU) every module the env uses."""
    import jax
    import jax.numpy as jnp

    from envs_mjx import scene
    from envs_mjx.env import Env

    env = Env(scene.build_scene(suites.load(suite, task)), nworld=2)
    state = env.reset(jax.vmap(jax.random.PRNGKey)(jnp.arange(2)))
    state = env.step(state, jnp.zeros((2, 7), jnp.float32))
    for r in res:
        jax.block_until_ready(env.render(state, r))


def touch_libero_task(suite: str, task: int, res=RENDER_RES) -> None:
    """Build LIBERO's own scene of `suite` task `task` (`LiberoEnv`) on the CPU with 2 worlds, reset
    (episodes 0 and 1), step, test success and render at each `res`, so that Warp creates (and
    loads for the CPU) every module the env uses."""
    import jax
    import jax.numpy as jnp

    from envs_mjx.libero_env import LiberoEnv

    env = LiberoEnv(suite, task, nworld=2)
    state = env.reset(jnp.arange(2))
    state = env.step(state, jnp.zeros((2, 7), jnp.float32))
    jax.block_until_ready(env.success(state))
    for r in res:
        jax.block_until_ready(env.render(state, r))


#: What `--scenes` picks: the function that touches one task's env.
TOUCH = {"primitive": touch_task, "libero": touch_libero_task}
#: `--suites` when not given: the stand-in's two suites; LIBERO-Object of LIBERO's scenes.
DEFAULT_SUITES = {"primitive": "libero_object,libero_spatial", "libero": "libero_object"}
LIBERO_SUITES, task_list = suites.LIBERO_SUITES, suites.task_list  # the suites and --tasks of both scenes


def loaded_modules() -> list:
    """Warp modules that have been loaded on some device in this process."""
    from warp._src import context

    return [m for m in context.user_modules.values() if m.execs]


class LaunchBlockDims:
    """Context manager that records the block sizes launches ask for, per module: on a CPU Warp
    runs every launch with a block of 1, but on a GPU a launch's `block_dim` selects a variant of
    its module (its own cache key). `.by_module` maps module name -> {block_dim, ...}."""

    def __init__(self):
        self.by_module: dict[str, set[int]] = {}

    def __enter__(self):
        import warp as wp

        self._saved = (wp.launch, wp.launch_tiled)

        def spy(fn):
            def launch(kernel, *args, **kwargs):
                bd = kwargs.get("block_dim")
                if bd is not None and hasattr(kernel, "module"):
                    self.by_module.setdefault(kernel.module.name, set()).add(int(bd))
                return fn(kernel, *args, **kwargs)

            return launch

        wp.launch, wp.launch_tiled = spy(wp.launch), spy(wp.launch_tiled)
        return self

    def __exit__(self, *exc):
        import warp as wp

        wp.launch, wp.launch_tiled = self._saved


FORMATS = ("cubin", "ptx")


def compile_for_gpu(modules, arch: int, block_dims: dict[str, set[int]] | None = None, formats=FORMATS) -> list[str]:
    """Compile each module in `formats`, CUBIN for `arch` and PTX for min(arch, Warp's default PTX
    arch), into Warp's kernel cache: its default-block-size variant and one per block size in
    `block_dims[module name]` (a module of generic kernels without overloads has nothing to
    compile and is skipped). -> the files written."""
    import warp as wp
    from warp._src import context

    ptx_arch = min(arch, context.runtime.default_ptx_arch)
    files = []
    for m in modules:
        if not any(not k.is_generic or k.overloads for k in m.kernels.values()):
            continue  # only generic kernels without overloads: nothing to compile ahead of time
        default = m.options["block_dim"]
        for bd in [default, *sorted((block_dims or {}).get(m.name, set()) - {default})]:
            m.options["block_dim"] = bd  # the variant a GPU launch with this block size loads
            try:
                if "cubin" in formats:
                    files += [str(p) for p in wp.compile_aot_module(m, arch=arch, use_ptx=False)]
                if "ptx" in formats:
                    files += [str(p) for p in wp.compile_aot_module(m, arch=ptx_arch, use_ptx=True)]
            finally:
                m.options["block_dim"] = default
    return files


def _one(suite: str, task: int, arch: int, res, formats=FORMATS, scenes: str = "primitive") -> dict:
    """In this process: touch one task's env (`TOUCH[scenes]`) and compile its modules. -> a summary
    dict."""
    import warp as wp

    wp.config.quiet = True
    t0 = time.time()
    with LaunchBlockDims() as launched:
        TOUCH[scenes](suite, task, res)
    t1 = time.time()
    mods = loaded_modules()
    files = compile_for_gpu(mods, arch, launched.by_module, formats)
    variants = sum(len(launched.by_module.get(m.name, set()) - {m.options["block_dim"]}) for m in mods)
    return {
        "scenes": scenes,
        "suite": suite,
        "task": task,
        "modules": len(mods),
        "block_dim_variants": variants,
        "files": len(files),
        "cpu_s": round(t1 - t0, 1),
        "nvrtc_s": round(time.time() - t1, 1),
    }


@cli.command
def main(argv=None) -> int:
    ap = cli.parser(__doc__.split("\n\n")[0], prog="python -m envs_mjx.precompile")
    ap.add_argument(
        "--scenes",
        default="primitive",
        choices=list(TOUCH),
        help="primitive: the stand-in scenes (envs_mjx.env.Env); libero: LIBERO's own (envs_mjx.libero_env.LiberoEnv)",
    )
    ap.add_argument(
        "--suites",
        default=None,
        help="comma-separated (default: libero_object,libero_spatial; with --scenes libero, libero_object)",
    )
    ap.add_argument(
        "--tasks", default="all", help="comma-separated task indices, or all (with --scenes libero: or BDDL stems)"
    )
    ap.add_argument("--arch", type=int, default=DEFAULT_ARCH, help="CUDA compute capability x 10 (90: H100/H200)")
    ap.add_argument("--res", default=",".join(map(str, RENDER_RES)), help="render resolutions to build")
    ap.add_argument(
        "--format",
        default="both",
        choices=["both", *FORMATS],
        help="what to write: Warp loads PTX where the driver is at least as new as Warp's "
        "toolkit, else CUBIN (both: either way)",
    )
    ap.add_argument("--cache-dir", default=None, help="Warp's kernel cache folder (default: Warp's own)")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)  # SUITE:TASK, in a child process
    args = ap.parse_args(argv)
    try:
        res = tuple(int(r) for r in args.res.split(","))
    except ValueError:
        cli.fail(f"--res {args.res!r}: expected comma-separated integers such as 112,256")
    if args.arch < 50:
        cli.fail(f"--arch {args.arch}: expected a compute capability times ten, e.g. 90 for sm_90 (H100)")
    formats = FORMATS if args.format == "both" else (args.format,)
    if args.cache_dir:
        os.environ["WARP_CACHE_PATH"] = os.path.abspath(args.cache_dir)
    if args.one:
        suite, task = args.one.rsplit(":", 1)
        cli.emit(_one(suite, int(task), args.arch, res, formats, args.scenes))
        return 0

    jobs = []
    for suite in (args.suites or DEFAULT_SUITES[args.scenes]).split(","):
        with cli.bad_input():
            tasks = task_list(args.scenes, suite, None if args.tasks == "all" else args.tasks)
        jobs += [(suite, t) for t in tasks]

    from tqdm import tqdm

    t0 = time.time()
    done = []
    for suite, task in tqdm(jobs, desc="envs_mjx.precompile", unit="task"):
        cmd = [
            sys.executable,
            "-m",
            "envs_mjx.precompile",
            "--one",
            f"{suite}:{task}",
            "--scenes",
            args.scenes,
            "--arch",
            str(args.arch),
            "--res",
            args.res,
            "--format",
            args.format,
        ]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            sys.stderr.write(out.stderr[-4000:])
            print(
                f"envs_mjx.precompile: {suite} task {task} failed (exit {out.returncode}); see above", file=sys.stderr
            )
            return 1
        done.append(json.loads(out.stdout.strip().splitlines()[-1]))
    import warp as wp

    wp.config.quiet = True
    wp.init()
    cache = wp.config.kernel_cache_dir
    cli.emit(
        {
            "scenes": args.scenes,
            "arch": args.arch,
            "tasks": len(done),
            "modules_compiled": sum(d["modules"] for d in done),
            "cache_dir": cache,
            "seconds": round(time.time() - t0, 1),
            "per_task": done,
        }
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
