"""Contact sheet of both camera views for every task of a suite, after reset (seed 0).

    python -m envs_mjx.sheet --suite libero_spatial --out docs/img/libero_spatial.png [--res 128]

Rows are tasks in LIBERO's order; columns are agentview | robot0_eye_in_hand, upright (row 0 of
each image at the top). Prints one JSON line last.
"""

from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image, ImageDraw

from envs_mjx import cli


@cli.command
def main(argv=None) -> int:
    ap = cli.parser(__doc__)
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--out", required=True)
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--tasks", default=None)
    args = ap.parse_args(argv)
    from envs_mjx import scene, suites
    from envs_mjx.env import Env

    with cli.bad_input():
        tasks = suites.parse_task_list(args.suite, args.tasks)
    label_w = 28
    rows = []
    for i in tasks:
        env = Env(scene.build_scene(suites.load(args.suite, i)), nworld=1)
        state = env.reset(jax.vmap(jax.random.PRNGKey)(jnp.zeros(1, jnp.uint32)))
        img = env.render(state, args.res)
        row = np.concatenate([np.asarray(img["agentview"][0]), np.asarray(img["robot0_eye_in_hand"][0])], axis=1)
        label = Image.new("RGB", (label_w, args.res), (255, 255, 255))
        ImageDraw.Draw(label).text((8, args.res // 2 - 6), str(i), fill=(0, 0, 0))
        rows.append(np.concatenate([np.asarray(label), row], axis=1))
        print(f"task {i}: rendered", flush=True)
    sheet = Image.fromarray(np.concatenate(rows, axis=0))
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    sheet.save(args.out, optimize=True)
    cli.emit({"suite": args.suite, "out": args.out, "tasks": tasks, "size": sheet.size})
    return 0


if __name__ == "__main__":
    sys.exit(main())
