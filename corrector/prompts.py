"""Prompt Recovery: a stage-specific directive appended to the unchanged instruction.

    recovery_prompt(q, record) == q + " Immediate recovery: " + directive

The original instruction is always kept in front, so a policy conditioned on it still knows the
task; the directive names the stage to redo and the objects involved (from the recovery record's
context). `parse` inverts the rule, which the embedded stand-in policy uses to read its prompt.
"""

from __future__ import annotations

import dataclasses
import re

from corrector.stages import Stage

MARKER = " Immediate recovery: "

# One directive per stage, filled with the context's object and goal names.
DIRECTIVES: dict[Stage, str] = {
    Stage.APPROACH: "find the {object} again where it is now and move the open gripper above it.",
    Stage.ALIGN: "line the open gripper up with the {object} again before going down to it.",
    Stage.GRASP: "the grasp missed; open the gripper, re-center on the {object} and grasp it again.",
    Stage.MOVE: "make sure the {object} is in the gripper, then carry it to the {goal}.",
    Stage.PLACE: "find the {goal} where it is now and place the {object} there.",
    Stage.UNKNOWN_FAILURE: "stop, look at the scene again, then pick up the {object} and place it on the {goal}.",
}


@dataclasses.dataclass(frozen=True)
class RecoveryRecord:
    """What the gate hands to prompt recovery: the routed stage and its context."""

    stage: Stage
    object: str  # human-readable target name, e.g. "alphabet soup"
    goal: str  # e.g. "basket"
    failure: str = ""  # the failure type that fired (teacher) or "" (learned verifier)


def directive(record: RecoveryRecord) -> str:
    if record.stage not in DIRECTIVES:
        raise ValueError(
            f"no recovery directive for stage {record.stage!r}; stages with one: {[s.name for s in DIRECTIVES]}"
        )
    return DIRECTIVES[record.stage].format(object=record.object, goal=record.goal)


def recovery_prompt(instruction: str, record: RecoveryRecord) -> str:
    """q + " Immediate recovery: " + directive. Raises if q already carries a directive."""
    if MARKER.strip() in instruction:
        raise ValueError("the instruction already contains a recovery directive; pass the original instruction")
    return instruction + MARKER + directive(record)


def _pattern(template: str) -> re.Pattern:
    parts = re.split(r"(\{object\}|\{goal\})", template)
    return re.compile("".join(".+?" if p in ("{object}", "{goal}") else re.escape(p) for p in parts) + "$")


_PATTERNS = {stage: _pattern(t) for stage, t in DIRECTIVES.items()}


def parse(prompt: str) -> tuple[str, Stage | None]:
    """prompt -> (original instruction, routed stage or None when there is no directive).
    A directive that matches no template routes to UNKNOWN_FAILURE."""
    if MARKER not in prompt:
        return prompt, None
    q, d = prompt.split(MARKER, 1)
    for stage, pat in _PATTERNS.items():
        if pat.match(d):
            return q, stage
    return q, Stage.UNKNOWN_FAILURE


def context_names(scene) -> tuple[str, str]:
    """(object, goal) words for a scene's recovery records: "alphabet soup", "basket". A goal that is
    no pick-and-place (LIBERO's Open of a drawer, TurnOn of the stove) names its argument for both:
    "wooden cabinet middle region", "flat stove" (the directives are worded for pick-and-place)."""
    if scene.target is None:
        (what, *_) = scene.spec.goal[0].args
        return (entity_name(what),) * 2
    return object_name(scene.target), object_name(scene.goal_owner or scene.goal)


def object_name(instance: str) -> str:
    """BDDL instance name -> words: "alphabet_soup_1" -> "alphabet soup"."""
    base = re.sub(r"_\d+$", "", instance)
    return base.replace("_", " ")


def entity_name(name: str) -> str:
    """BDDL object or region name -> words without instance numbers: "wooden_cabinet_1_middle_region"
    -> "wooden cabinet middle region"."""
    return re.sub(r"_\d+(?=_|$)", "", name).replace("_", " ")
