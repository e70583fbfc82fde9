"""Spatial phrases of an instruction that tell instances of one category apart ("the black bowl
from table center", "the bowl next to the stove", "the zone on the right", LIBERO-Spatial's "the
black bowl between the plate and the ramekin and place it ...", "... on the cookie box and place
it ..."): which of the
candidate positions a phrase picks. Left and right, front and back are as a person facing the
scene from the agent-view camera says them (right: larger x, front: smaller y, the robot's base
side), the table centre is the world origin of the scene."""

from __future__ import annotations

import re

import numpy as np

NEAR = r"\b(?:next to|beside|near|by) the (\w+(?: \w+)?)"
ON = r"\b(?:on top of|on|in|inside)(?: the \w+ drawer of)? the ([a-z ]+?) and (?:place|put)\b"
BETWEEN = r"\bbetween the ([a-z ]+?) and the ([a-z ]+?) and (?:place|put)\b"
SIDES = {"right": (0, 1.0), "left": (0, -1.0), "front": (1, -1.0), "back": (1, 1.0), "behind": (1, 1.0)}


def pick(instruction: str, noun: str, candidates: dict[str, np.ndarray],
         landmarks: dict[str, np.ndarray]) -> str | None:
    """The candidate (name -> position) that the instruction's phrase about `noun` picks, or
    None where it says nothing that tells them apart. `landmarks`: other registered instances
    by a word of their name ("stove", "plate") for "next to the stove", "between the plate and
    the ramekin", "on the cookie box" (a plural or singular word matches: cookie, cookies)."""
    text = instruction.lower()
    at = text.find(noun)
    tail = text[at:] if at >= 0 else text
    if re.search(r"\b(table )?cent(er|re)\b", tail):
        return min(candidates, key=lambda n: float(np.linalg.norm(candidates[n][:2])))
    # next to a landmark; on or in one, said before the clause goes on ("the black bowl on the ramekin and place
    # it ..."); between two
    for pattern in (NEAR, ON):
        m = re.search(pattern, tail)
        mark = m and _landmark(m.group(1), landmarks)
        if mark is not None:
            return _nearest(candidates, mark)
    between = re.search(BETWEEN, tail)
    if between:
        a, b = (_landmark(between.group(k), landmarks) for k in (1, 2))
        if a is not None and b is not None:
            return _nearest(candidates, (a + b) / 2)
    side = re.search(r"\b(?:on|at|to) the (right|left|front|back)\b|\b(behind)\b", tail)
    if side:
        axis, sign = SIDES[side.group(1) or side.group(2)]
        return max(candidates, key=lambda n: sign * float(candidates[n][axis]))
    return None


def _landmark(phrase: str, landmarks: dict[str, np.ndarray]) -> np.ndarray | None:
    """The landmark a phrase names by one of its words, the head (last) word first."""
    for word in reversed(phrase.split()):
        for form in (word, word + "s", word[:-1] if word.endswith("s") else word):
            if form in landmarks:
                return np.asarray(landmarks[form])
    return None


def _nearest(candidates: dict[str, np.ndarray], mark: np.ndarray) -> str:
    return min(candidates, key=lambda n: float(np.linalg.norm(candidates[n][:2] - mark[:2])))
