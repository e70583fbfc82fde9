"""Spatial phrases of an instruction that tell instances of one category apart ("the black bowl
from table center", "the bowl next to the stove", "the zone on the right"): which of the
candidate positions a phrase picks. Left and right, front and back are as a person facing the
scene from the agent-view camera says them (right: larger x, front: smaller y, the robot's base
side), the table centre is the world origin of the scene."""

from __future__ import annotations

import re

import numpy as np

SIDES = {"right": (0, 1.0), "left": (0, -1.0), "front": (1, -1.0), "back": (1, 1.0), "behind": (1, 1.0)}


def pick(instruction: str, noun: str, candidates: dict[str, np.ndarray],
         landmarks: dict[str, np.ndarray]) -> str | None:
    """The candidate (name -> position) that the instruction's phrase about `noun` picks, or
    None where it says nothing that tells them apart. `landmarks`: other registered instances
    by a word of their name ("stove", "plate") for "next to the stove"."""
    text = instruction.lower()
    at = text.find(noun)
    tail = text[at:] if at >= 0 else text
    if re.search(r"\b(table )?cent(er|re)\b", tail):
        return min(candidates, key=lambda n: float(np.linalg.norm(candidates[n][:2])))
    near = re.search(r"\b(?:next to|beside|near|by) the (\w+)", tail)
    if near and near.group(1) in landmarks:
        mark = landmarks[near.group(1)]
        return min(candidates, key=lambda n: float(np.linalg.norm(candidates[n][:2] - mark[:2])))
    side = re.search(r"\b(?:on|at|to) the (right|left|front|back)\b|\b(behind)\b", tail)
    if side:
        axis, sign = SIDES[side.group(1) or side.group(2)]
        return max(candidates, key=lambda n: sign * float(candidates[n][axis]))
    return None
