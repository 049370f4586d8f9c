"""Contact sheets of a suite's tasks: the primitive scenes after reset, or LIBERO's own scenes beside
the original LIBERO's render of the same initial state.

    python -m envs_mjx.sheet --suite libero_spatial --out docs/img/libero_spatial.png [--res 128]
    python -m envs_mjx.sheet --libero --suite libero_object --out docs/img/libero_object_sheet.png \\
        [--init 0] [--tasks 0,3] [--tile 160] [--json docs/img/libero_sheets.json] [--cache DIR]

Primitive scenes (default): rows are tasks in LIBERO's order; columns are agentview |
robot0_eye_in_hand after ``Env.reset`` (seed 0), upright (row 0 of each image at the top).

``--libero``: rows are tasks in LIBERO's order (any of LIBERO's five suites), each under a caption
(task index and LIBERO's instruction); columns are port agentview | original agentview | port wrist
| original wrist, all from LIBERO's initial state ``--init`` of the task, upright, each 256 px
frame shrunk to a ``--tile`` px tile. The port's frames are LIBERO's scene compiled here
(``libero_scene.build``) put in that state as ``set_init_state`` leaves it (``replay.Replay``)
and rendered by MJX-Warp (``libero_obs.Renderer``, one world); the original's come from the
original LIBERO in its reference venv (``reference.serve``: the frames it records before its
first step). Under each port tile: the RMSE of the port's frame against the original's [of 255,
both at 256 px]. The figures also go to ``--json`` (default: ``libero_sheets.json`` beside
``--out``), one entry per suite, other suites' entries kept. ``--cache DIR`` keeps each task's
frames (``DIR/<suite>_<task>_init<I>_port.npz`` and ``_original.npz``) and reuses them, so a
sheet can be redrawn without rendering again. ``--samples K`` renders the port's frames with K x K
samples per pixel (LIBERO's 4x MSAA is 2 x 2; 1 renders ~4x faster) and files the figures under
``<suite>_sK`` in the JSON. The sheet is saved as a palette PNG with as many
colours (256 down to 32) as keep it under 590 KB (the figure is for looking at; the RMSE is
measured on the 256 px frames before any of this).

Needs LIBERO's assets and robosuite's models cached (``python -m envs_mjx.libero_data --assets``,
``--robot``) and the reference venv (``python -m envs_mjx.reference --create``). On CPU a task
takes 35-60 s (the port's compile and render, then the original's env). Prints one line
per task and one JSON line last.
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import sys
import tempfile
from collections.abc import Mapping, Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from envs_mjx import cli

#: LIBERO's two views, the sheet's view order, and what the captions call them.
VIEWS: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
VIEW_LABELS = {"agentview": "agentview", "robot0_eye_in_hand": "wrist"}
#: Columns of a LIBERO sheet: (source, view), left to right.
COLUMNS: tuple[tuple[str, str], ...] = tuple((src, v) for v in VIEWS for src in ("port", "original"))
TILE = 160  # px: a 256 px frame shrunk to a tile a sheet of 10 rows x 4 columns shows whole
FONT_PX = 11  # caption text height [px]
CAPTION_H = 16  # px: the strip above each row (task) and under each tile (RMSE)
HEADER_H = 20  # px: the column titles at the top
GAP = 2  # px between tiles: a white seam so neighbouring frames read as separate
#: Palettes a sheet's PNG tries, most colours first, keeping the first under MAX_BYTES (a 10-task
#: sheet of 160 px tiles: ~780 KB with 256 colours, ~530 KB with 64; median cut, no dithering).
PALETTES: tuple[int, ...] = (256, 192, 128, 96, 64, 48, 32)
MAX_BYTES = 590_000  # a sheet in docs stays under 600 KB
RAW_PX = 256  # LIBERO's camera resolution (openpi's), at which the RMSE is measured
BACKGROUND = (255, 255, 255)
BAND = (225, 225, 225)  # a row's caption strip: sets each task apart from the tile captions
INK = (0, 0, 0)


# --------------------------------------------------------------------------
# Layout (pure: images in, images out)
# --------------------------------------------------------------------------


def font(size: int = FONT_PX) -> ImageFont.ImageFont:
    """Pillow's bundled font at ``size`` px (no system font needed)."""
    return ImageFont.load_default(size=size)


def fit_text(text: str, width: int, fnt: ImageFont.ImageFont | None = None) -> str:
    """``text``, cut and ended with "..." where it would be wider than ``width`` px in ``fnt``."""
    fnt = fnt or font()
    if fnt.getlength(text) <= width:
        return text
    while text and fnt.getlength(text + "...") > width:
        text = text[:-1]
    return text.rstrip() + "..."


def strip(text: str, width: int, height: int = CAPTION_H, background=BACKGROUND) -> np.ndarray:
    """(height, width, 3) uint8: ``text`` in black on ``background``, left-aligned, cut to fit."""
    img = Image.new("RGB", (width, height), background)
    fnt = font()
    ImageDraw.Draw(img).text((3, (height - FONT_PX) // 2 - 1), fit_text(text, width - 6, fnt), fill=INK, font=fnt)
    return np.asarray(img)


def tile(frame: np.ndarray, size: int = TILE) -> np.ndarray:
    """(H, W, 3) uint8 upright frame -> (size, size, 3) uint8 (area-averaged: no aliasing)."""
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[-1] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"a frame is (H, W, 3) uint8; got {frame.shape} {frame.dtype}")
    return np.asarray(Image.fromarray(frame).resize((size, size), Image.Resampling.BOX))


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    """Root-mean-square difference of two uint8 frames of one shape [of 255]."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"frames differ in shape: {a.shape} vs {b.shape}")
    return float(np.sqrt(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)))


def short_name(index: int, language: str) -> str:
    """A row's caption: ``"3  pick up the bbq sauce and place it in the basket"``."""
    return f"{index}  {language}"


def tile_caption(source: str, view: str, error: float | None) -> str:
    """The strip under a tile: the port's with its RMSE, the original's with its name."""
    name = f"{source} {VIEW_LABELS.get(view, view)}"
    return name if error is None else f"{name}  RMSE {error:.1f}"


def _hcat(parts: Sequence[np.ndarray], gap: int = GAP) -> np.ndarray:
    h = parts[0].shape[0]
    seam = np.full((h, gap, 3), 255, np.uint8)
    out = [parts[0]]
    for p in parts[1:]:
        out += [seam, p]
    return np.concatenate(out, axis=1)


def sheet_width(ncols: int = len(COLUMNS), size: int = TILE, gap: int = GAP) -> int:
    return ncols * size + (ncols - 1) * gap


def row_image(caption: str, tiles: Sequence[np.ndarray], captions: Sequence[str], gap: int = GAP) -> np.ndarray:
    """One task's row: a caption strip over the tiles side by side, each over its own caption.

    ``tiles``: (S, S, 3) uint8 each. Returns (CAPTION_H + S + CAPTION_H + gap, width, 3) uint8,
    width = len(tiles) * S + (len(tiles) - 1) * gap (the bottom gap is the seam to the next row).
    """
    if len(tiles) != len(captions):
        raise ValueError(f"{len(tiles)} tiles but {len(captions)} tile captions")
    size = tiles[0].shape[1]
    body = _hcat([np.concatenate([t, strip(c, size)], axis=0) for t, c in zip(tiles, captions)], gap)
    top = strip(caption, body.shape[1], background=BAND)
    return np.concatenate([top, body, np.full((gap, body.shape[1], 3), 255, np.uint8)], axis=0)


def header(title: str, labels: Sequence[str], size: int = TILE, gap: int = GAP) -> np.ndarray:
    """(HEADER_H + CAPTION_H, width, 3) uint8: the sheet's title over the column titles."""
    width = sheet_width(len(labels), size, gap)
    cols = _hcat([strip(label, size) for label in labels], gap)
    return np.concatenate([strip(title, width, HEADER_H), cols], axis=0)


def libero_row(
    index: int, language: str, port: Mapping, original: Mapping, size: int = TILE
) -> tuple[np.ndarray, dict]:
    """One task's row of a LIBERO sheet and its RMSE per view.

    ``port`` / ``original``: {view: (256, 256, 3) uint8} in LIBERO's raw orientation (bottom row
    first), both views of :data:`VIEWS`. Returns (row image, {view: RMSE of 255}); tiles upright.
    """
    for name, frames in (("port", port), ("original", original)):
        missing = [v for v in VIEWS if v not in frames]
        if missing:
            raise ValueError(f"the {name}'s frames lack {missing}; expected {list(VIEWS)}")
    errors = {v: round(rmse(port[v], original[v]), 2) for v in VIEWS}
    frames = {"port": port, "original": original}
    tiles = [tile(np.asarray(frames[src][v])[::-1], size) for src, v in COLUMNS]  # raw -> upright
    captions = [tile_caption(src, v, errors[v] if src == "port" else None) for src, v in COLUMNS]
    return row_image(short_name(index, language), tiles, captions), errors


def compose(rows: Sequence[np.ndarray], top: np.ndarray | None = None) -> Image.Image:
    """The sheet (RGB): ``top`` (if any) over the rows."""
    parts = ([top] if top is not None else []) + list(rows)
    return Image.fromarray(np.concatenate(parts, axis=0))


def encode_png(img: Image.Image, max_bytes: int = MAX_BYTES, palettes: Sequence[int] = PALETTES) -> tuple[bytes, int]:
    """(PNG bytes, colours): ``img`` as a palette PNG with the most colours of ``palettes`` whose
    file fits ``max_bytes``, else the fewest's."""
    for colours in palettes:
        q = img.quantize(colours, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        buf = io.BytesIO()
        q.save(buf, "PNG", optimize=True)
        if buf.tell() <= max_bytes:
            break
    return buf.getvalue(), colours


def summary(per_task: Mapping[int, Mapping[str, float]]) -> dict:
    """{view: {"mean", "max", "argmax"}} over the tasks' RMSE."""
    out = {}
    for v in VIEWS:
        vals = {t: e[v] for t, e in per_task.items()}
        worst = max(vals, key=vals.get)
        out[v] = {"mean": round(float(np.mean(list(vals.values()))), 2), "max": vals[worst], "argmax": worst}
    return out


def read_json(path: pathlib.Path) -> dict:
    """The figures JSON at ``path`` ({} if there is none); ValueError if it is not a JSON object."""
    if not path.exists():
        return {}
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not JSON ({e}); move it away or pass another --json") from e
    if not isinstance(doc, dict):
        raise ValueError(
            f"{path} holds a JSON {type(doc).__name__}, not an object; move it away or pass another --json"
        )
    return doc


def update_json(path: pathlib.Path, suite: str, entry: dict) -> dict:
    """Writes ``entry`` as ``suite``'s figures in the JSON at ``path``, other suites' kept
    (written to a temporary file, then renamed). Returns the whole document."""
    doc = read_json(path) | {suite: entry}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)
    return doc


# --------------------------------------------------------------------------
# Frames (the port's and the original's)
# --------------------------------------------------------------------------


def port_frames(
    suite: str, task: int, init: int = 0, samples: int | None = None
) -> tuple[object, dict[str, np.ndarray]]:
    """(LiberoScene, {view: (256, 256, 3) uint8 raw}): the port's LIBERO scene in initial state
    ``init``, as ``set_init_state`` leaves it, rendered with one world (``samples`` per pixel and
    axis; default ``libero_obs.ObsConfig``'s, LIBERO's 2 x 2). FileNotFoundError when LIBERO's
    assets or robosuite's models are not cached; ValueError for a bad init."""
    from envs_mjx import libero_data, libero_obs, libero_scene, replay

    replay.check_assets(suite, task)
    # episode 0: the original's fixtures after env.seed + one env.reset(), whatever the init.
    scene = libero_scene.build(suite, task, episode=0)
    states = libero_data.init_states(suite, scene.stem)
    if not 0 <= init < len(states):
        raise ValueError(f"{suite} task {task} has initial states 0..{len(states) - 1}; got {init}")
    obs_cfg = libero_obs.ObsConfig() if samples is None else libero_obs.ObsConfig(samples_per_pixel=samples)
    rp = replay.Replay(scene.model, scene.objects, nworld=1, obs_cfg=obs_cfg)
    d, _, _ = rp.reset(states[init : init + 1])
    return scene, {v: np.asarray(f[0]) for v, f in rp.render(d).items()}


def original_frames(suite: str, task: int, init: int = 0) -> dict[str, np.ndarray]:
    """{view: (256, 256, 3) uint8 raw}: the original LIBERO's frames of initial state ``init``
    (``reference.serve`` of one zero action, which records the frames ``set_init_state`` leaves
    before stepping)."""
    from envs_mjx import reference

    with tempfile.TemporaryDirectory(prefix="vla-sheet-") as tmp:
        out = pathlib.Path(tmp) / "ref.npz"
        reference.serve(suite, task, init, actions=np.zeros((1, 7)), out=out, passive_substeps=0)
        with np.load(out) as z:
            return {v: np.asarray(z[f"init_{v}_image"]) for v in VIEWS}


def _default_samples() -> int:
    from envs_mjx import libero_obs

    return libero_obs.ObsConfig().samples_per_pixel


def _cached(path: pathlib.Path | None, make) -> dict:
    """``make()`` -> {name: array or str}, kept in ``path`` (.npz) and read back from it if there."""
    if path is not None and path.exists():
        with np.load(path) as z:
            return {k: (str(z[k]) if z[k].dtype.kind == "U" else z[k]) for k in z.files}
    out = make()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez_compressed(tmp, **out)
        os.replace(tmp, path)
    return out


def task_frames(suite: str, task: int, init: int, cache: pathlib.Path | None, samples: int | None = None) -> dict:
    """{"language", "stem", "port": {view: frame}, "original": {view: frame}} of one task, from
    ``cache`` where it holds them (the port's and the original's kept apart; the port's per
    ``samples``), else rendered and stored there."""
    key = f"{suite}_{task}_init{init}"

    def port():
        scene, frames = port_frames(suite, task, init, samples)
        return {"language": scene.language, "stem": scene.stem, **frames}

    port_key = key if samples is None else f"{key}_s{samples}"
    p = _cached(cache / f"{port_key}_port.npz" if cache else None, port)
    o = _cached(cache / f"{key}_original.npz" if cache else None, lambda: original_frames(suite, task, init))
    return {"language": p["language"], "stem": p["stem"], "port": {v: p[v] for v in VIEWS}, "original": o}


def libero_sheet(
    suite: str, tasks: Sequence[int], init: int, size: int, cache: pathlib.Path | None, samples: int | None = None
):
    """(sheet image, {task: {"stem", "language", view: RMSE}}), printing one line per task."""
    import time

    rows, figures = [], {}
    for t in tasks:
        t0 = time.time()
        f = task_frames(suite, t, init, cache, samples)
        row, errors = libero_row(t, f["language"], f["port"], f["original"], size)
        rows.append(row)
        figures[t] = {"stem": f["stem"], "language": f["language"], **errors}
        shown = ", ".join(f"{VIEW_LABELS[v]} {e:.2f}" for v, e in errors.items())
        print(f"{suite} task {t}: RMSE {shown} ({time.time() - t0:.0f} s)", flush=True)
    labels = [f"{src} {VIEW_LABELS[v]}" for src, v in COLUMNS]
    title = f"{suite}, initial state {init}: the port (MJX-Warp) | the original LIBERO; RMSE of 255 at {RAW_PX} px"
    return compose(rows, header(title, labels, size)), figures


# --------------------------------------------------------------------------
# Commands
# --------------------------------------------------------------------------


def _primitive(args) -> int:
    import jax
    import jax.numpy as jnp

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


def _tasks(suite: str, spec: str | None, init: int) -> list[int]:
    """The tasks of ``--tasks`` (default all), each checked to have initial state ``init``."""
    from envs_mjx import libero_data, reference

    order = libero_data.task_order(suite)  # ValueError naming LIBERO's suites for an unknown one
    if not spec:
        tasks = list(range(len(order)))
    else:
        try:
            tasks = [reference.resolve_task(suite, x)[0] for x in spec.split(",") if x.strip()]
        except ValueError as e:
            raise ValueError(f"--tasks takes comma-separated task indices like 0,3: {e}") from None
    if not tasks:
        raise ValueError(f"--tasks names no task; {suite} has tasks 0..{len(order) - 1}")
    for t in tasks:
        reference.resolve_init(suite, order[t], init)
    return tasks


def _libero(args) -> int:
    from envs_mjx import reference, replay

    out = pathlib.Path(args.out)
    with cli.bad_input():
        if args.init < 0:
            raise ValueError(f"--init is an initial state's index (0..49); got {args.init}")
        tasks = _tasks(args.suite, args.tasks, args.init)
        if not 32 <= args.tile <= RAW_PX:
            raise ValueError(f"--tile is a tile's side in px, 32..{RAW_PX}; got {args.tile}")
        if args.samples is not None and not 1 <= args.samples <= 4:
            raise ValueError(f"--samples is samples per pixel and axis, 1..4 (LIBERO's: 2); got {args.samples}")
        if out.suffix.lower() != ".png":
            raise ValueError(f"--out is the sheet's .png; got {args.out}")
        json_path = pathlib.Path(args.json) if args.json else out.parent / "libero_sheets.json"
        read_json(json_path)  # a bad file is refused before the work, not after it
        cache = pathlib.Path(args.cache) if args.cache else None
        tag = "" if args.samples is None else f"_s{args.samples}"
        if cache is None or any(
            not (cache / f"{args.suite}_{t}_init{args.init}{tag}_port.npz").exists() for t in tasks
        ):
            replay.check_assets(args.suite, tasks[0])
    with cli.bad_input(reference.ReferenceEnvError):  # no venv and none can be built: says how
        img, figures = libero_sheet(args.suite, tasks, args.init, args.tile, cache, args.samples)
    png, colours = encode_png(img)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp.png")
    tmp.write_bytes(png)
    os.replace(tmp, out)
    entry = {
        "init": args.init,
        "tile_px": args.tile,
        "samples_per_pixel": args.samples or _default_samples(),
        "rmse_of": f"255, {RAW_PX} px frames, raw orientation",
        "sheet": out.name,
        "palette_colours": colours,
        "tasks": {str(t): f for t, f in figures.items()},
        "summary": summary(figures),
    }
    update_json(json_path, args.suite if args.samples is None else f"{args.suite}_s{args.samples}", entry)
    cli.emit(
        {
            "suite": args.suite,
            "out": str(out),
            "json": str(json_path),
            "tasks": tasks,
            "size": img.size,
            "bytes": len(png),
            "colours": colours,
            "summary": entry["summary"],
        }
    )
    return 0


@cli.command
def main(argv=None) -> int:
    ap = cli.parser(__doc__)
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--out", required=True)
    ap.add_argument("--tasks", default=None, help="comma-separated task indices (default: all)")
    ap.add_argument("--res", type=int, default=128, help="primitive scenes: frame size [px]")
    ap.add_argument("--libero", action="store_true", help="LIBERO's scenes beside the original LIBERO's render")
    ap.add_argument("--init", type=int, default=0, help="--libero: LIBERO's initial state")
    ap.add_argument("--tile", type=int, default=TILE, help="--libero: tile side [px]")
    ap.add_argument("--json", default=None, help="--libero: RMSE figures (default: libero_sheets.json beside --out)")
    ap.add_argument(
        "--samples", type=int, default=None, help="--libero: the port's samples per pixel and axis (LIBERO's: 2)"
    )
    ap.add_argument("--cache", default=None, help="--libero: folder keeping each task's frames for a redraw")
    args = ap.parse_args(argv)
    return _libero(args) if args.libero else _primitive(args)


if __name__ == "__main__":
    sys.exit(main())
