"""Tests of the BDDL parser (envs_mjx/bddl.py) on LIBERO's 130 task files."""

from __future__ import annotations

import hashlib
import json
import pathlib
import pickle
import re
import subprocess
import sys

import pytest

from envs_mjx import bddl, libero_data
from envs_mjx.bddl import BDDLError, Predicate, ProblemClass, Region

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
EXPECTED_COUNTS = {
    "libero_spatial": 10,
    "libero_object": 10,
    "libero_goal": 10,
    "libero_10": 10,
    "libero_90": 90,
}
SOUP_TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
DRAWER_BOWL_TASK = "pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate"
STOVE_MOKA_TASK = "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"
#: sha256 of the `sha256sum`-style manifest ("DIGEST  SUITE/NAME.bddl" lines, suites in LIBERO's
#: order, names sorted) of the 130 files of libero==0.1.1's libero/libero/bddl_files.
LIBERO_0_1_1_BDDL_DIGEST = "0f0298fb2fd8bb392a0d9559d68ffd04c11be152c7151fb5a308053bf52538fc"


# --------------------------------------------------------------------------
# LIBERO's files
# --------------------------------------------------------------------------


def test_check_all_counts_every_suite():
    assert bddl.check_all() == EXPECTED_COUNTS


def test_files_are_byte_identical_to_libero_0_1_1():
    lines = [
        f"{hashlib.sha256(path.read_bytes()).hexdigest()}  {suite}/{path.name}"
        for suite in bddl.SUITES
        for path in bddl.suite_files(suite)
    ]
    assert hashlib.sha256("\n".join(lines).encode()).hexdigest() == LIBERO_0_1_1_BDDL_DIGEST


def test_only_liberos_five_suites_are_listed():
    folders = {entry.name for entry in bddl.bddl_root().iterdir() if entry.is_dir()}
    assert set(bddl.SUITES) < folders
    assert "libero_object_swap" in folders  # a LIBERO-PRO variant, beside the original
    with pytest.raises(BDDLError, match="unknown suite 'libero_object_swap'"):
        bddl.suite_files("libero_object_swap")


def test_suite_files_sorted_and_only_bddl():
    for suite, count in EXPECTED_COUNTS.items():
        files = bddl.suite_files(suite)
        names = [f.name for f in files]
        assert len(files) == count
        assert names == sorted(names)
        assert all(name.endswith(".bddl") for name in names)
        assert "tasks_info.txt" not in names


def test_every_file_is_consistent():
    problem_classes = set()
    predicate_names = set()
    for suite in bddl.SUITES:
        for path in bddl.suite_files(suite):
            spec = bddl.parse_file(path)
            assert spec.suite == suite
            assert spec.name == path.name.removesuffix(".bddl")
            assert spec.language and spec.language == " ".join(spec.language.split())
            assert spec.goal
            for key, region in spec.regions.items():
                assert key == region.full_name
                assert all(len(r) == bddl.RANGE_LEN for r in region.ranges)
            assert not set(spec.fixtures) & set(spec.objects)
            problem_classes.add(spec.problem_class)
            predicate_names |= {p.name for p in spec.init + spec.goal}
    assert problem_classes == set(ProblemClass)
    assert predicate_names == {"on", "in", "open", "close", "turnon", "turnoff"}


def test_alphabet_soup_task():
    spec = bddl.load_task("libero_object", SOUP_TASK)
    assert spec.suite == "libero_object"
    assert spec.name == SOUP_TASK
    assert spec.problem_name == "LIBERO_Floor_Manipulation"
    assert spec.problem_class is ProblemClass.FLOOR
    assert spec.language == "Pick the alphabet soup and place it in the basket"

    assert list(spec.regions)[:2] == ["floor_bin_region", "floor_target_object_region"]
    assert len(spec.regions) == 8
    bin_region = spec.regions["floor_bin_region"]
    assert bin_region == Region(name="bin_region", target="floor", ranges=((-0.01, 0.25, 0.01, 0.27),))
    assert bin_region.yaw_rotation == ()
    assert bin_region.rgba is None
    contain = spec.regions["basket_1_contain_region"]
    assert contain.name == "contain_region"
    assert contain.target == "basket_1"
    assert contain.ranges == ()

    assert spec.fixtures == {"floor": "floor"}
    assert spec.objects == {
        "alphabet_soup_1": "alphabet_soup",
        "basket_1": "basket",
        "salad_dressing_1": "salad_dressing",
        "cream_cheese_1": "cream_cheese",
        "milk_1": "milk",
        "tomato_sauce_1": "tomato_sauce",
        "butter_1": "butter",
    }
    assert spec.obj_of_interest == ("alphabet_soup_1", "basket_1")
    assert len(spec.init) == 7
    assert spec.init[0] == Predicate("on", ("alphabet_soup_1", "floor_target_object_region"))
    assert spec.init[-1] == Predicate("on", ("basket_1", "floor_bin_region"))
    assert spec.goal == (Predicate("in", ("alphabet_soup_1", "basket_1_contain_region")),)


def test_drawer_bowl_task():
    spec = bddl.load_task("libero_spatial", DRAWER_BOWL_TASK)
    assert spec.problem_class is ProblemClass.TABLETOP
    assert spec.language == (
        "Pick the akita black bowl in the top layer of the wooden cabinet and place it on the plate"
    )
    assert spec.objects["akita_black_bowl_1"] == "akita_black_bowl"
    assert spec.objects["akita_black_bowl_2"] == "akita_black_bowl"
    assert len(spec.objects) == 5
    assert spec.fixtures == {
        "main_table": "table",
        "wooden_cabinet_1": "wooden_cabinet",
        "flat_stove_1": "flat_stove",
    }
    cabinet = spec.regions["main_table_cabinet_region"]
    assert cabinet.ranges == ((0.02, -0.28, 0.04, -0.26),)
    assert cabinet.yaw_rotation == ((2.6613777765410678, 2.7242096296128633),)
    assert spec.regions["wooden_cabinet_1_top_region"].target == "wooden_cabinet_1"
    assert Predicate("open", ("wooden_cabinet_1_top_region",)) in spec.init
    assert spec.init[0] == Predicate("in", ("akita_black_bowl_1", "wooden_cabinet_1_top_region"))
    assert spec.goal == (Predicate("on", ("akita_black_bowl_1", "plate_1")),)


def test_multi_predicate_goal():
    spec = bddl.load_task("libero_10", STOVE_MOKA_TASK)
    assert spec.problem_class is ProblemClass.KITCHEN
    assert spec.language == "turn on the stove and put the moka pot on it"
    assert spec.goal == (
        Predicate("turnon", ("flat_stove_1",)),
        Predicate("on", ("moka_pot_1", "flat_stove_1_cook_region")),
    )
    assert spec.obj_of_interest == ("moka_pot_1", "flat_stove_1")


def test_spec_value_semantics():
    first = bddl.load_task("libero_10", STOVE_MOKA_TASK)
    second = bddl.load_task("libero_10", STOVE_MOKA_TASK + ".bddl")
    assert first == second
    assert pickle.loads(pickle.dumps(first)) == first
    with pytest.raises(TypeError):
        hash(first)
    with pytest.raises(AttributeError):
        first.language = "x"  # type: ignore[misc]
    assert hash(first.goal[0]) == hash(Predicate("turnon", ("flat_stove_1",)))
    assert json.loads(json.dumps(first.to_dict()))["goal"] == [
        ["turnon", "flat_stove_1"],
        ["on", "moka_pot_1", "flat_stove_1_cook_region"],
    ]


def test_parse_file_accepts_str_path():
    traversable = bddl.suite_files("libero_object")[0]
    from_str = bddl.parse_file(str(traversable))
    assert from_str == bddl.parse_file(traversable)
    assert from_str.suite == "libero_object"


def test_file_outside_liberos_data_has_no_suite(tmp_path, monkeypatch):
    path = tmp_path / "libero_object" / "mine.bddl"
    path.parent.mkdir()
    path.write_text(VALID)
    with monkeypatch.context() as patch:  # parsing one's own file never fetches LIBERO's data
        patch.setattr(libero_data, "data_dir", lambda: pytest.fail("fetched LIBERO's data"))
        spec = bddl.parse_file(path)
    assert spec.suite is None
    assert spec.name == "mine"
    assert spec.path == str(path)
    copy = tmp_path / "bddl_files" / "libero_object" / f"{SOUP_TASK}.bddl"
    copy.parent.mkdir(parents=True)
    copy.write_bytes(bddl.suite_files("libero_object")[0].read_bytes())
    assert bddl.parse_file(copy).suite is None  # shaped like LIBERO's, but elsewhere


def test_unknown_suite_lists_valid_ones():
    with pytest.raises(BDDLError, match="libero_spatial, libero_object, libero_goal"):
        bddl.suite_files("libero_100")


def test_unknown_task_lists_close_matches():
    with pytest.raises(BDDLError) as err:
        bddl.load_task("libero_object", "pick_up_the_alphabet_soup_and_place_it_in_the_bin")
    assert SOUP_TASK in str(err.value)


# --------------------------------------------------------------------------
# Hand-written text
# --------------------------------------------------------------------------

# Line numbers matter: the malformed cases below edit single lines.
VALID = """\
(define (problem LIBERO_Floor_Manipulation)
  (:domain robosuite)
  (:language Pick the soup)
  (:regions
    (bin_region
      (:target floor)
      (:ranges ((-0.01 0.25 0.01 0.27)))
    )
  )
  (:fixtures
    floor - floor
  )
  (:objects
    soup_1 soup_2 - alphabet_soup
  )
  (:obj_of_interest soup_1)
  (:init (On soup_1 floor_bin_region))
  (:goal (And (On soup_1 floor_bin_region)))
)
"""


def edit(line: int, new: str | None) -> str:
    """VALID with 1-based ``line`` replaced by ``new`` (``None`` deletes it)."""
    lines = VALID.splitlines()
    if new is None:
        del lines[line - 1]
    else:
        lines[line - 1] = new
    return "\n".join(lines) + "\n"


def test_valid_text():
    spec = bddl.parse_text(VALID, "mine.bddl")
    assert spec.name == "mine"
    assert spec.suite is None
    assert spec.objects == {"soup_1": "alphabet_soup", "soup_2": "alphabet_soup"}
    assert spec.regions["floor_bin_region"].ranges == ((-0.01, 0.25, 0.01, 0.27),)
    assert spec.goal == (Predicate("on", ("soup_1", "floor_bin_region")),)


def test_language_whitespace_and_comments():
    text = edit(3, "  (:language  Pick   the ; a comment )\n   soup\t)")
    assert bddl.parse_text(text).language == "Pick the soup"


def test_single_goal_and_nested_and():
    single = bddl.parse_text(edit(18, "  (:goal (In soup_1 floor_bin_region))"))
    assert single.goal == (Predicate("in", ("soup_1", "floor_bin_region")),)
    nested = bddl.parse_text(edit(18, "  (:goal (and (On soup_1 floor_bin_region) (AND (On soup_2 soup_1))))"))
    assert nested.goal == (
        Predicate("on", ("soup_1", "floor_bin_region")),
        Predicate("on", ("soup_2", "soup_1")),
    )


def test_region_yaw_and_rgba():
    text = edit(7, "      (:yaw_rotation ((0.0 1.5))) (:rgba (0 0 1 0.5)) (:ranges ((0 0 1 1)))")
    region = bddl.parse_text(text).regions["floor_bin_region"]
    assert region.ranges == ((0.0, 0.0, 1.0, 1.0),)
    assert region.yaw_rotation == ((0.0, 1.5),)
    assert region.rgba == (0.0, 0.0, 1.0, 0.5)


MALFORMED = {
    # name: (text, line, substring of the message)
    "unclosed_define": (edit(19, None), 18, "expected ')' to close '(define' opened at line 1"),
    "unclosed_regions": (  # (:regions swallows the rest, the last ')' closes it
        edit(9, None),
        18,
        "expected ')' to close '(define' opened at line 1",
    ),
    "unclosed_inner": (
        VALID.replace("(:goal (And (On soup_1 floor_bin_region)))\n)", "(:goal (And (On soup_1"),
        18,
        "expected ')' to close '(On' opened at line 18, found end of file",
    ),
    "extra_close": (edit(12, "  ))"), 13, "expected end of file after '(define' opened at line 1"),
    "extra_close_at_end": (edit(19, "))"), 19, "unexpected ')' with no matching '('"),
    "missing_language": (edit(3, None), 1, "expected a '(:language ...)' section"),
    "empty_language": (edit(3, "  (:language)"), 3, "expected an instruction"),
    "unknown_problem": (
        edit(1, "(define (problem LIBERO_Moon_Manipulation)"),
        1,
        "LIBERO_Floor_Manipulation, LIBERO_Tabletop_Manipulation",
    ),
    "region_without_target": (edit(6, ""), 5, "expected '(:target NAME)' in region 'bin_region'"),
    "range_of_three": (
        edit(7, "      (:ranges ((-0.01 0.25 0.01)))"),
        7,
        "expected 4 numbers (x_min y_min x_max y_max)",
    ),
    "range_not_numeric": (
        edit(7, "      (:ranges ((-0.01 abc 0.01 0.27)))"),
        7,
        "expected a number in :ranges of region 'bin_region', found 'abc'",
    ),
    "range_nan": (edit(7, "      (:ranges ((nan 0 1 1)))"), 7, "found 'nan'"),
    "range_inverted": (edit(7, "      (:ranges ((1 0 0 1)))"), 7, "x_min <= x_max"),
    "object_without_category": (edit(14, "    soup_1 soup_2"), 14, "expected '- CATEGORY'"),
    "category_missing_after_dash": (edit(14, "    soup_1 soup_2 -"), 14, "expected a category"),
    "duplicate_object": (edit(14, "    soup_1 floor - soup"), 14, "duplicate declaration of 'floor'"),
    "empty_predicate": (edit(17, "  (:init ())"), 17, "expected a predicate like '(On a b)', found '()'"),
    "undeclared_argument": (edit(17, "  (:init (On soup_3 floor_bin_region))"), 17, "found 'soup_3'"),
    "wrong_arity": (edit(18, "  (:goal (On soup_1))"), 18, "expected 2 argument(s) to '(On'"),
    "unknown_predicate": (edit(17, "  (:init (Under soup_1 floor))"), 17, "found '(Under'"),
    "not_is_rejected": (
        edit(18, "  (:goal (Not (On soup_1 floor_bin_region)))"),
        18,
        "found '(Not'",
    ),
    "empty_and": (edit(18, "  (:goal (And))"), 18, "expected at least one goal predicate"),
    "two_goal_formulas": (
        edit(18, "  (:goal (On soup_1 floor) (On soup_2 floor))"),
        18,
        "expected exactly one formula",
    ),
    "unknown_section": (edit(16, "  (:scene_properties x)"), 16, "found '(:scene_properties'"),
    "empty_file": ("", 1, "expected '(define ...)', found end of file"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_text_names_file_and_line(case):
    text, line, expected = MALFORMED[case]
    path = f"bad_{case}.bddl"
    with pytest.raises(BDDLError) as err:
        bddl.parse_text(text, path)
    message = str(err.value)
    assert message.startswith(f"{path}:{line}: "), message
    assert expected in message, message
    assert err.value.path == path
    assert err.value.line == line


def test_malformed_file_error_names_full_path(tmp_path):
    path = tmp_path / "bad.bddl"
    path.write_text(edit(7, "      (:ranges ((-0.01 0.25 0.01)))"))
    with pytest.raises(BDDLError, match=rf"^{re.escape(str(path))}:7: expected 4 numbers"):
        bddl.parse_file(path)


# --------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "envs_mjx.bddl", *args],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_cli_check_all_prints_json_last():
    result = run_cli("--check-all")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert "libero_object: 10 files" in lines
    assert json.loads(lines[-1]) == {**EXPECTED_COUNTS, "total": 130}


def test_cli_prints_spec_json():
    result = run_cli(f"libero_object/{SOUP_TASK}")
    assert result.returncode == 0, result.stderr
    spec = json.loads(result.stdout)
    assert spec["problem_class"] == "floor"
    assert spec["goal"] == [["in", "alphabet_soup_1", "basket_1_contain_region"]]
    assert spec["regions"]["floor_bin_region"]["ranges"] == [[-0.01, 0.25, 0.01, 0.27]]


def test_cli_malformed_file_exits_2_without_traceback(tmp_path):
    path = tmp_path / "bad.bddl"
    path.write_text(edit(19, None))
    result = run_cli(str(path))
    assert result.returncode == 2
    assert f"{path}:18: expected ')' to close '(define'" in result.stderr
    assert "Traceback" not in result.stderr
