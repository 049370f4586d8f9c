"""Manipulation stages: one enum shared by the teacher, the verifier, the gate and the prompts.

The verifier's stage head predicts the first five (`PREDICTED`); SUCCESS comes from the
environment's goal predicate, and UNKNOWN_FAILURE is what the gate routes to when the stage
estimate is not confident enough.
"""

from __future__ import annotations

import enum


class Stage(enum.IntEnum):
    APPROACH = 0  # move above the target object
    ALIGN = 1  # orient and descend around it
    GRASP = 2  # close the gripper on it
    MOVE = 3  # lift and carry it to the goal
    PLACE = 4  # lower onto / into the goal and release
    SUCCESS = 5
    UNKNOWN_FAILURE = 6


PREDICTED = (Stage.APPROACH, Stage.ALIGN, Stage.GRASP, Stage.MOVE, Stage.PLACE)
NUM_PREDICTED = len(PREDICTED)  # classes of the verifier's stage head
