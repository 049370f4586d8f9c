"""Task suites in LIBERO's order (LIBERO's `libero_suite_task_map`), with openpi's step caps.

`SUITES` are the suites the stand-in scenes (`envs_mjx.scene`) build; `OPENPI_MAX_STEPS` holds
openpi's caps of all five of LIBERO's suites (`openpi_step_cap`, for `envs_mjx.libero_env`).

python -m envs_mjx.suites            # lists suites and tasks, then one JSON line
"""

from __future__ import annotations

import dataclasses
import sys

from envs_mjx import bddl, cli

#: openpi's per-suite episode caps (examples/libero/main.py `max_steps`) [control steps], after
#: its 10 wait steps.
OPENPI_MAX_STEPS = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}


@dataclasses.dataclass(frozen=True)
class Suite:
    name: str
    tasks: tuple[str, ...]  # BDDL file stems, LIBERO's task order
    max_steps: int  # openpi's per-suite episode cap [control steps]


#: Which scenes an env is built over: the LIBERO-like primitive scenes (``envs_mjx.scene``) or
#: LIBERO's own (``envs_mjx.libero_scene``, ``envs_mjx.libero_env``); ``envs_mjx.env.make``.
SCENES = ("primitive", "libero")
#: Where an episode of LIBERO's scenes starts: LIBERO's initial state e mod 50, a seeded placement, or
#: the 50 then the placements (``libero_env.table_size``).
INIT_STATES = ("libero", "sampled", "mixed")


def add_scene_arguments(parser) -> None:
    """``--scenes`` and ``--init-states`` of the commands that build envs (eval.run, train.collect)."""
    parser.add_argument(
        "--scenes",
        default="primitive",
        choices=SCENES,
        help="primitive: the LIBERO-like scenes; libero: LIBERO's own (assets, initial states, OSC_POSE)",
    )
    parser.add_argument(
        "--init-states",
        default="libero",
        choices=INIT_STATES,
        help="--scenes libero: episode e from LIBERO's initial state e mod 50 (libero), a seeded placement "
        "(sampled: more variety), or row e of the 50 followed by the placements (mixed)",
    )


#: The suites `LiberoEnv` builds (LIBERO's floor and tabletop scenes).
LIBERO_SUITES = ("libero_object", "libero_spatial", "libero_goal")


def task_list(scenes: str, suite: str, spec: str | None) -> list[int]:
    """`--tasks` of `suite` ('0,3'; None: every task) -> task indices in LIBERO's order. LIBERO's
    scenes also take BDDL stems. ValueError for an unknown suite or task, FileNotFoundError
    (saying what to fetch) where LIBERO's assets are not cached."""
    if scenes == "primitive":
        if suite not in SUITES:
            raise ValueError(
                f"unknown suite {suite!r}; the stand-in scenes build {', '.join(SUITES)} (LIBERO's own "
                f"scenes, {', '.join(LIBERO_SUITES)}: --scenes libero)"
            )
        return parse_task_list(suite, spec)
    from envs_mjx import libero_data, reference, replay

    if suite not in LIBERO_SUITES:
        raise ValueError(
            f"--scenes libero: unknown suite {suite!r}; LiberoEnv builds {', '.join(LIBERO_SUITES)} of LIBERO's suites"
        )
    if not replay.assets_available():
        raise FileNotFoundError(
            f"--scenes libero: LIBERO's assets or robosuite's robot models are not cached; fetch them with "
            f"{replay.FETCH_ASSETS} (~550 MB)"
        )
    if not spec:
        return list(range(len(libero_data.task_order(suite))))
    return [reference.resolve_task(suite, t)[0] for t in spec.split(",") if t.strip()]


def check_scene_arguments(args) -> None:
    """ValueError for ``--init-states`` other than LIBERO's without ``--scenes libero``."""
    if args.scenes != "libero" and args.init_states != "libero":
        raise ValueError(
            f"--init-states {args.init_states} takes --scenes libero (the primitive scenes always place by seed)"
        )


SUITES = {
    "libero_spatial": Suite(
        "libero_spatial",
        (
            "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate",
            "pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate",
            "pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate",
            "pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate",
            "pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate",
            "pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate",
            "pick_up_the_black_bowl_next_to_the_cookie_box_and_place_it_on_the_plate",
            "pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate",
            "pick_up_the_black_bowl_next_to_the_plate_and_place_it_on_the_plate",
            "pick_up_the_black_bowl_on_the_wooden_cabinet_and_place_it_on_the_plate",
        ),
        max_steps=OPENPI_MAX_STEPS["libero_spatial"],
    ),
    "libero_object": Suite(
        "libero_object",
        (
            "pick_up_the_alphabet_soup_and_place_it_in_the_basket",
            "pick_up_the_cream_cheese_and_place_it_in_the_basket",
            "pick_up_the_salad_dressing_and_place_it_in_the_basket",
            "pick_up_the_bbq_sauce_and_place_it_in_the_basket",
            "pick_up_the_ketchup_and_place_it_in_the_basket",
            "pick_up_the_tomato_sauce_and_place_it_in_the_basket",
            "pick_up_the_butter_and_place_it_in_the_basket",
            "pick_up_the_milk_and_place_it_in_the_basket",
            "pick_up_the_chocolate_pudding_and_place_it_in_the_basket",
            "pick_up_the_orange_juice_and_place_it_in_the_basket",
        ),
        max_steps=OPENPI_MAX_STEPS["libero_object"],
    ),
}


def get_suite(name: str) -> Suite:
    try:
        return SUITES[name]
    except KeyError:
        raise ValueError(f"unknown suite {name!r}; available: {', '.join(SUITES)}") from None


def step_cap(suite: str, max_steps: int | None = None) -> int:
    """An episode's cap on normal control steps: `max_steps`, or the suite's own (openpi's) for None.
    The one place a command's `--max-steps` default is resolved. ValueError for a suite that is not
    one of LIBERO's or a cap below 1."""
    cap = openpi_step_cap(suite) if max_steps is None else int(max_steps)
    if cap < 1:
        raise ValueError(f"max_steps must be >= 1 (None: the suite's cap), got {max_steps}")
    return cap


def openpi_step_cap(suite: str) -> int:
    """openpi's episode cap of any of LIBERO's five suites [control steps]; ValueError for another name."""
    try:
        return OPENPI_MAX_STEPS[suite]
    except KeyError:
        raise ValueError(f"unknown suite {suite!r}; openpi caps {', '.join(OPENPI_MAX_STEPS)}") from None


def load(suite: str, task: int | str) -> bddl.TaskSpec:
    """The BDDL spec of a suite's task, by index (LIBERO's order) or file stem."""
    s = get_suite(suite)
    if isinstance(task, int):
        if not 0 <= task < len(s.tasks):
            raise ValueError(f"{suite} has tasks 0..{len(s.tasks) - 1}; got {task}")
        task = s.tasks[task]
    return bddl.load_task(suite, task)


def parse_task_list(suite: str, spec: str | None) -> list[int]:
    """'0,3' -> [0, 3]; None -> all tasks of the suite."""
    n = len(get_suite(suite).tasks)
    if not spec:
        return list(range(n))
    try:
        out = [int(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--tasks takes comma-separated task indices like 0,3; got {spec!r}") from None
    bad = [i for i in out if not 0 <= i < n]
    if bad:
        raise ValueError(f"{suite} has tasks 0..{n - 1}; got {bad}")
    return out


@cli.command
def main(argv=None) -> int:
    cli.parser(__doc__).parse_args(argv)
    listing = {}
    for s in SUITES.values():
        print(f"{s.name} (max {s.max_steps} steps)")
        rows = []
        for i, stem in enumerate(s.tasks):
            spec = bddl.load_task(s.name, stem)
            print(f"  {i}: {spec.language}")
            rows.append({"index": i, "name": stem, "language": spec.language})
        listing[s.name] = {"max_steps": s.max_steps, "tasks": rows}
    cli.emit(listing)
    return 0


if __name__ == "__main__":
    sys.exit(main())
