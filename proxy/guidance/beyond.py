"""Mechanisms beyond the paper, as configuration: each has an id (``X``) and is measured paired
against the paper-exact method (docs/mechanisms.md, "Beyond the paper"). A proxy runs the
`DEFAULT` ones unless `--beyond` names its own set (``--beyond none``: the paper-exact method);
the benchmark's ``reguide`` is always the paper-exact method, ``reguide:X1`` names its own.

X1 grasp-height gate (`gate.Gate`): after an approach hand-back, a close command of the policy
   over the instructed object but above the demonstrated close-height band is held open while
   the hand descends into the band along the policy's own lateral motion, and until the grasp
   the descent keeps over the table.
X2 hand-back retry (`target.retry_target`): the approach transport that follows a hand-back of
   the same stage (a no-progress certificate, S7) goes to the other demonstrated altitude over
   the same grasp point, not to the configuration that made no progress.
X3 predicted dwell (`monitors.CarryMonitor`): S5's dwelling over a rival destination also asks
   the chunk's predicted position of the held object to stay within the rival's radius.
X4 passing carry (`monitors.CarryMonitor`): S5's dwelling over a rival destination does not count
   while the chunk brings the held object at least one carry step nearer the instructed
   destination.
"""

from __future__ import annotations

from dataclasses import dataclass

from stats.schema import Stats

from .ablations import parse_ids

NAMES = {"X1": "grasp-height-gate", "X2": "hand-back-retry", "X3": "predicted-dwell", "X4": "passing-carry"}
DEFAULT = frozenset({"X1"})
"""What a proxy runs when `--beyond` is not given: the mechanisms that won paired on the learned
backbones and lost on none of the others (the rule and the figures: docs/results/beyond-paper)."""
NONE = "none"   # --beyond none: the paper-exact method


class BeyondError(ValueError):
    """A beyond-paper switch that is unknown, or that the statistics file cannot serve."""


@dataclass(frozen=True)
class Beyond:
    ids: frozenset[str] = frozenset()

    @staticmethod
    def parse(spec: str | None) -> Beyond:
        """From a comma list of ids (X1..X4) or names (see `NAMES`); empty or ``none``: the
        paper-exact method."""
        if spec is not None and spec.strip().lower() == NONE:
            return Beyond()
        return Beyond(parse_ids(spec, NAMES, "mechanism", BeyondError))

    @staticmethod
    def resolve(spec: str | None, stats: Stats | None) -> tuple[Beyond, str | None]:
        """The switches a proxy runs with, and a note for its log: the named ones (`spec`; a
        statistics file that cannot serve them is refused, `check`), or with `spec` None the
        `DEFAULT` ones less those the file cannot serve, which the note names."""
        if spec is not None:
            chosen = Beyond.parse(spec)
            if stats is not None:
                chosen.check(stats)
            return chosen, None
        chosen = Beyond(DEFAULT)
        if stats is None:
            return chosen, None
        try:
            chosen.check(stats)
            return chosen, None
        except BeyondError as exc:
            return Beyond(DEFAULT - {"X1"}), f"X1, on by default, is off: {exc}"

    @property
    def gate(self) -> bool:
        return "X1" in self.ids

    @property
    def retry(self) -> bool:
        return "X2" in self.ids

    @property
    def dwell(self) -> bool:
        return "X3" in self.ids

    @property
    def passing(self) -> bool:
        return "X4" in self.ids

    def check(self, stats: Stats) -> None:
        """Refuse a statistics file that lacks what a chosen mechanism reads: X1 reads the
        close-height bands, which files mined before statistics version 4 do not hold."""
        if self.gate and stats.globals.close_band is None:
            raise BeyondError(
                f"X1 (grasp-height gate) reads the close-height bands, which {stats.path or 'this statistics file'} "
                "does not hold (mined before statistics version 4, or from demonstrations without a gripper "
                "command); mine it again: reguide-stats mine DEMOS -o FILE")
