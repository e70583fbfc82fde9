"""Ablations of the paper (Sec. 4.3, App. C.3) as configuration: each id switches mechanisms
off in one place, the engine asks `Ablations` rather than branching on ids.

A1 naive transport: once to the fixed height (``fixed_height`` of the statistics file's
   constants, 0.25 m) over the instructed object at the start, once to it over the destination
   after the grasp, then hand back; no other trigger.
A2 without competing referents: no habitual or watch set (the instructed referent alone).
A3 without chunk commitment: proximity replaces the endpoint test; suppression on the
   instructed object, carry gates, the first-decision unseen rule, dissolution and failure to
   bind go too.
A4 without pre-contact sets: a fixed target at the fixed height over the referent, no posture target,
   descent tolerance or acceptance region.
A5 without bounded transport: clipped residual commands, no step bounds, gains, height
   profile or floor.
A6 without hand-back assistance: no descent corridor after the first landing.
"""

from __future__ import annotations

from dataclasses import dataclass

NAMES = {
    "A1": "naive-transport", "A2": "no-competing-referents", "A3": "no-chunk-commitment",
    "A4": "no-precontact-sets", "A5": "no-bounded-transport", "A6": "no-hand-back-assistance",
}

@dataclass(frozen=True)
class Ablations:
    ids: frozenset[str] = frozenset()

    @staticmethod
    def parse(spec: str | None) -> Ablations:
        """From a comma list of ids (A1..A6) or names (see `NAMES`); empty: the full method."""
        if not spec:
            return Ablations()
        by_name = {v: k for k, v in NAMES.items()}
        ids = set()
        for part in (p.strip() for p in spec.split(",") if p.strip()):
            key = part.upper() if part.upper() in NAMES else by_name.get(part)
            if key is None:
                raise ValueError(
                    f"unknown ablation {part!r}; choose from " + ", ".join(f"{k} ({v})" for k, v in NAMES.items())
                )
            ids.add(key)
        return Ablations(frozenset(ids))

    naive = property(lambda self: "A1" in self.ids)
    competitors = property(lambda self: "A2" not in self.ids and "A1" not in self.ids)
    commitment = property(lambda self: "A3" not in self.ids)
    precontact = property(lambda self: "A4" not in self.ids and "A1" not in self.ids)
    bounded = property(lambda self: "A5" not in self.ids)
    assist = property(lambda self: "A6" not in self.ids)
