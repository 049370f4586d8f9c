"""envs_mjx.sheet's LIBERO contact sheet: layout, RMSE and the command on synthetic frames (fast: no
assets, no reference venv), and the port's tiles of one LIBERO task (slow, needs LIBERO's assets)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image

from envs_mjx import sheet

S = sheet.TILE
ROW_H = 2 * sheet.CAPTION_H + S + sheet.GAP
WIDTH = 4 * S + 3 * sheet.GAP


def frame(colour, top=None) -> np.ndarray:
    """(256, 256, 3) uint8 raw frame of one colour; ``top``: the colour of raw rows 0..127 (the
    bottom half of the picture once upright)."""
    f = np.full((256, 256, 3), colour, np.uint8)
    if top is not None:
        f[:128] = top
    return f


def views(a, b):
    return {"agentview": a, "robot0_eye_in_hand": b}


def test_rmse_of_255():
    assert sheet.rmse(frame(10), frame(10)) == 0.0
    assert sheet.rmse(frame(0), frame(12)) == pytest.approx(12.0)
    half = frame(0, top=20)  # half the pixels off by 20
    assert sheet.rmse(half, frame(0)) == pytest.approx(np.sqrt(200.0))
    with pytest.raises(ValueError, match="differ in shape"):
        sheet.rmse(frame(0), frame(0)[:128])


def test_tile_area_averages():
    checker = np.zeros((256, 256, 3), np.uint8)
    checker[::2, ::2] = 255
    checker[1::2, 1::2] = 255
    t = sheet.tile(checker, 128)
    assert t.shape == (128, 128, 3) and t.dtype == np.uint8
    assert np.all(np.abs(t.astype(int) - 128) <= 1)  # each 2 x 2 block averages to grey
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        sheet.tile(np.zeros((256, 256), np.uint8))


def test_fit_text_cuts_to_width():
    fnt = sheet.font()
    long = "pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate " * 3
    cut = sheet.fit_text(long, 200, fnt)
    assert cut.endswith("...") and fnt.getlength(cut) <= 200
    assert sheet.fit_text("0  short", 200, fnt) == "0  short"


def test_captions():
    assert sheet.short_name(3, "put the bowl on the plate") == "3  put the bowl on the plate"
    assert sheet.tile_caption("port", "agentview", 8.123) == "port agentview  RMSE 8.1"
    assert sheet.tile_caption("original", "robot0_eye_in_hand", None) == "original wrist"


def test_libero_row_layout_order_and_orientation():
    """Columns port agentview | original agentview | port wrist | original wrist, tiles upright
    (raw rows 0..127, the picture's bottom, end up at the tile's bottom), RMSE per view."""
    red, green, blue, grey = (200, 0, 0), (0, 200, 0), (0, 0, 200), (90, 90, 90)
    port = views(frame(red, top=grey), frame(blue, top=grey))
    original = views(frame(tuple(c + 10 if c else 0 for c in red), top=grey), frame(green, top=grey))
    row, errors = sheet.libero_row(4, "put the bowl on the plate", port, original)
    assert row.shape == (ROW_H, WIDTH, 3) and row.dtype == np.uint8
    assert errors["agentview"] == pytest.approx(np.sqrt(10**2 / 2 / 3), abs=0.01)  # half the pixels, one channel
    assert errors["robot0_eye_in_hand"] == pytest.approx(
        round(sheet.rmse(port["robot0_eye_in_hand"], original["robot0_eye_in_hand"]), 2)
    )
    y0 = sheet.CAPTION_H
    expected = [(200, 0, 0), (210, 0, 0), (0, 0, 200), (0, 200, 0)]
    for k, colour in enumerate(expected):
        x0 = k * (S + sheet.GAP)
        t = row[y0 : y0 + S, x0 : x0 + S].astype(int)
        assert np.abs(t[S // 4, S // 2] - colour).max() <= 1, k  # upper half: raw rows 128..255
        assert np.abs(t[3 * S // 4, S // 2] - grey).max() <= 1, k  # lower half: raw rows 0..127
    seam = row[y0 : y0 + S, S : S + sheet.GAP]
    assert (seam == 255).all()
    band = row[: sheet.CAPTION_H]
    assert (band != 255).any() and (band == sheet.BAND).all(axis=-1).mean() > 0.8  # grey strip with text
    under = row[y0 + S : y0 + S + sheet.CAPTION_H]
    assert all((under[:, k * (S + sheet.GAP) : k * (S + sheet.GAP) + S] < 128).any() for k in range(4))


def test_libero_row_names_a_missing_view():
    with pytest.raises(ValueError, match="the original's frames lack"):
        sheet.libero_row(0, "x", views(frame(0), frame(0)), {"agentview": frame(0)})


def test_encode_png_fits_budget_or_takes_fewest_colours():
    rng = np.random.default_rng(0)
    img = sheet.compose([rng.integers(0, 256, (ROW_H, WIDTH, 3), dtype=np.uint8) for _ in range(2)])
    assert img.size == (WIDTH, 2 * ROW_H)
    png, colours = sheet.encode_png(img, max_bytes=10**9)
    assert colours == sheet.PALETTES[0]
    back = Image.open(io.BytesIO(png))
    assert back.mode == "P" and back.size == img.size
    png, colours = sheet.encode_png(img, max_bytes=1)  # nothing fits: the smallest palette
    assert colours == sheet.PALETTES[-1] and len(Image.open(io.BytesIO(png)).getcolors()) <= colours


def test_summary_and_json_keep_other_suites(tmp_path):
    per_task = {0: {"agentview": 8.0, "robot0_eye_in_hand": 6.0}, 1: {"agentview": 12.0, "robot0_eye_in_hand": 2.0}}
    s = sheet.summary(per_task)
    assert s["agentview"] == {"mean": 10.0, "max": 12.0, "argmax": 1}
    assert s["robot0_eye_in_hand"] == {"mean": 4.0, "max": 6.0, "argmax": 0}
    path = tmp_path / "sheets.json"
    sheet.update_json(path, "libero_goal", {"x": 1})
    doc = sheet.update_json(path, "libero_object", {"x": 2})
    assert json.loads(path.read_text()) == doc == {"libero_goal": {"x": 1}, "libero_object": {"x": 2}}
    path.write_text("{not json")
    with pytest.raises(ValueError, match="is not JSON"):
        sheet.update_json(path, "libero_goal", {})


def _fill_cache(cache, suite, tasks, init=0):
    for t in tasks:
        np.savez_compressed(
            cache / f"{suite}_{t}_init{init}_port.npz",
            language=f"task {t} words",
            stem=f"task_{t}",
            **views(frame(100), frame(50)),
        )
        np.savez_compressed(cache / f"{suite}_{t}_init{init}_original.npz", **views(frame(100 + t), frame(50)))


def test_libero_command_from_cached_frames(tmp_path, capsys):
    """The whole --libero command on frames already in its cache: no assets, no reference venv."""
    cache = tmp_path / "cache"
    cache.mkdir()
    _fill_cache(cache, "libero_goal", [0, 3])
    out = tmp_path / "img" / "goal.png"
    code = sheet.main(
        ["--libero", "--suite", "libero_goal", "--tasks", "0,3", "--out", str(out), "--cache", str(cache)]
    )
    assert code == 0
    img = Image.open(out)
    assert img.size == (WIDTH, sheet.HEADER_H + sheet.CAPTION_H + 2 * ROW_H)
    doc = json.loads((out.parent / "libero_sheets.json").read_text())
    entry = doc["libero_goal"]
    assert entry["tasks"]["3"]["agentview"] == 3.0 and entry["tasks"]["0"]["agentview"] == 0.0
    assert entry["tasks"]["3"]["robot0_eye_in_hand"] == 0.0 and entry["tasks"]["3"]["stem"] == "task_3"
    assert entry["summary"]["agentview"] == {"mean": 1.5, "max": 3.0, "argmax": 3}
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["bytes"] == out.stat().st_size and last["tasks"] == [0, 3]


def test_libero_samples_read_their_own_frames_and_file_their_own_entry(tmp_path):
    """--samples K reads the port's frames cached under <key>_sK and files the figures under
    <suite>_sK, leaving the default entry alone."""
    cache = tmp_path / "cache"
    cache.mkdir()
    _fill_cache(cache, "libero_goal", [0, 3])
    for t in (0, 3):  # the 1-sample frames: the default's, renamed
        (cache / f"libero_goal_{t}_init0_port.npz").rename(cache / f"libero_goal_{t}_init0_s1_port.npz")
    out = tmp_path / "img" / "goal.png"
    argv = ["--libero", "--suite", "libero_goal", "--tasks", "0,3", "--out", str(out), "--cache", str(cache)]
    assert sheet.main([*argv, "--samples", "1"]) == 0
    doc = json.loads((out.parent / "libero_sheets.json").read_text())
    assert set(doc) == {"libero_goal_s1"} and doc["libero_goal_s1"]["samples_per_pixel"] == 1
    assert doc["libero_goal_s1"]["tasks"]["3"]["agentview"] == 3.0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--suite", "libero_nowhere"], "unknown suite"),
        (["--suite", "libero_goal", "--tasks", "10"], "has tasks 0..9"),
        (["--suite", "libero_goal", "--tile", "8"], "--tile"),
        (["--suite", "libero_goal", "--init", "-1"], "--init"),
        (["--suite", "libero_goal", "--init", "50"], "has initial states 0..49"),
        (["--suite", "libero_goal", "--tasks", ","], "names no task"),
        (["--suite", "libero_goal", "--json", "BAD_JSON"], "is not JSON"),
        (["--suite", "libero_goal", "--samples", "0"], "--samples"),
    ],
)
def test_libero_bad_input(tmp_path, capsys, argv, message):
    (tmp_path / "bad.json").write_text("[1,")
    argv = [str(tmp_path / "bad.json") if a == "BAD_JSON" else a for a in argv]
    assert sheet.main(["--libero", *argv, "--out", str(tmp_path / "s.png")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "s.png").exists()


@pytest.mark.slow
@pytest.mark.needs_assets
def test_port_tiles_of_libero_object_task_0():
    """The port's frames of LIBERO-Object task 0, initial state 0: two distinct 256 px views with
    a scene in them, laid out as a sheet row (against themselves: RMSE 0)."""
    scene, port = sheet.port_frames("libero_object", 0, 0)
    assert scene.stem == "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
    for v in sheet.VIEWS:
        assert port[v].shape == (256, 256, 3) and port[v].dtype == np.uint8
        assert port[v].std() > 10  # not a blank frame
    assert sheet.rmse(port["agentview"], port["robot0_eye_in_hand"]) > 20  # two different cameras
    row, errors = sheet.libero_row(0, scene.language, port, port)
    assert errors == {"agentview": 0.0, "robot0_eye_in_hand": 0.0}
    assert row.shape == (ROW_H, WIDTH, 3)
