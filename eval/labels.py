"""Display names of configurations and conditions, and the order rows and columns take.

order({"learned_prompt", "no_assist"}, CONFIG_LABELS)   # -> ["no_assist", "learned_prompt"]
"""

from __future__ import annotations

# The paper's row order: the frozen policy alone, then the two monitors.
CONFIG_LABELS = {
    "no_assist": "No Assistance",
    "rule_prompt": "Rule + Prompt",
    "learned_prompt": "Learned Binary + Prompt",
}
# The paper's column order: the protocol's conditions, milder first.
CONDITION_LABELS = {
    "clean": "Clean",
    "action_noise": "Action noise",
    "target_shift": "Target shift",
    "goal_shift": "Goal shift",
    "combined": "Combined",
}


def order(present, known) -> list:
    """The names in `present`: those in `known` in its order, then any others sorted."""
    return [x for x in known if x in present] + sorted(x for x in present if x not in known)


def config_label(config: str) -> str:
    """'rule_prompt' -> 'Rule + Prompt'; an unknown configuration keeps its name."""
    return CONFIG_LABELS.get(config, config)


def condition_label(condition: str) -> str:
    """'target_shift' -> 'Target shift'; an unknown one keeps its name."""
    return CONDITION_LABELS.get(condition, condition)


def column_label(column: str) -> str:
    """A condition column's header: its label, or the name capitalised ('average' -> 'Average')."""
    return CONDITION_LABELS.get(column, column.capitalize())
