"""Episode boundaries for a client that sends no ``reguide/episode`` key: the session itself
says when a new episode starts.

- a new connection (a new session) starts the first episode;
- a prompt that changes starts a new one;
- a jump of the tool position beyond what one replan of the demonstrated motion allows (the
  robot was reset) starts a new one: more than `JUMP_MARGIN` times the motion of `replan` steps
  at the demonstrated step bound, and at least `JUMP_FLOOR`. Turns are not a signal: a policy
  may turn its hand faster than the demonstrations did (a scripted one does, by half a turn in
  one replan), and a reset that only turns the hand back is rare.

A client's own ``reguide/episode`` wins where it sends one (the session uses that key's side
channel as it is).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

JUMP_MARGIN = 2.0
"""How many times the demonstrated motion of one replan the tool may move between two
observations before the move counts as a reset (the step bound is a Q.95 of the demonstrated
steps; a policy's commands are held in the demonstrated envelope, G12)."""
JUMP_FLOOR = 0.08
"""[m] The smallest jump that counts as a reset, whatever the step bound."""


@dataclass(frozen=True)
class Boundary:
    episode: str     # the id of the episode this observation belongs to
    new: bool        # this observation starts it
    why: str         # "connection", "prompt", "jump 0.312 m" (empty when not new)


class Episodes:
    """The episodes of one session (see the module's docstring). `step` [m]: the demonstrated
    step bound per control step; `replan`: the control steps executed per observation."""

    def __init__(self, session: int, step: float, replan: int) -> None:
        self.session = session
        self.jump = max(JUMP_FLOOR, JUMP_MARGIN * step * replan)
        self.count = 0
        self.last_why = ""   # why the current episode began
        self._prompt: str | None = None
        self._pos: np.ndarray | None = None

    def observe(self, prompt: str, pos: np.ndarray) -> Boundary:
        why = ""
        if self.count == 0:
            why = "connection"
        elif prompt != self._prompt:
            why = "prompt"
        else:
            moved = float(np.linalg.norm(pos - self._pos))
            if moved > self.jump:
                why = f"jump {moved:.3f} m"
        self._prompt, self._pos = prompt, np.asarray(pos, float)
        if why:
            self.count += 1
            self.last_why = why
        return Boundary(f"s{self.session}-e{self.count}", bool(why), why)
