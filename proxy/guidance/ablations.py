"""Ablations of the paper (Sec. 4.3, App. C.3) as configuration: `Ablations.strategies` is the
one place that knows what each id replaces; the engine is built with the strategies it picks
(`strategies`, `monitors`, `planner`) and never asks which ablation runs.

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

from stats.schema import Stats

from . import strategies as st
from .gains import Gains
from .monitors import ApproachMonitor, CarryMonitor, NaiveApproach, NaiveCarry
from .planner import Clipped, Planner

NAMES = {
    "A1": "naive-transport", "A2": "no-competing-referents", "A3": "no-chunk-commitment",
    "A4": "no-precontact-sets", "A5": "no-bounded-transport", "A6": "no-hand-back-assistance",
}


def parse_ids(spec: str | None, names: dict[str, str], kind: str, error: type[ValueError] = ValueError) -> frozenset:
    """The ids of a comma list of ids or names (`names`: id -> name), case-free; an unknown one
    raises `error`, naming it and every choice (`kind`: what an id is, for the message)."""
    by_name = {v: k for k, v in names.items()}
    ids = set()
    for part in (p.strip() for p in (spec or "").split(",") if p.strip()):
        key = part.upper() if part.upper() in names else by_name.get(part)
        if key is None:
            raise error(f"unknown {kind} {part!r}; choose from " + ", ".join(f"{k} ({v})" for k, v in names.items()))
        ids.add(key)
    return frozenset(ids)


@dataclass(frozen=True)
class Strategies:
    """What the engine is built with; `Strategies()` is the full method."""

    approach: type[ApproachMonitor] = ApproachMonitor   # the approach triggers (A1: `NaiveApproach`)
    carry: type[CarryMonitor] = CarryMonitor            # the carry triggers (A1: `NaiveCarry`)
    binding: st.Commitment = st.Commitment()             # S3 (A3: `Proximity`)
    rivals: st.Rivals = st.Rivals()                      # S1 (A1, A2: `NoRivals`)
    targets: st.Demonstrated = st.Demonstrated()         # G3-G5 (A1, A4: `Fixed`)
    planner: type[Planner] = Planner                     # G6, G7 (A5: `Clipped`)
    assist: st.Assist = st.Assist()                      # G9, G11 (A1: `NaiveAssist`, A6: `Unassisted`)


@dataclass(frozen=True)
class Ablations:
    ids: frozenset[str] = frozenset()

    @staticmethod
    def parse(spec: str | None) -> Ablations:
        """From a comma list of ids (A1..A6) or names (see `NAMES`); empty: the full method."""
        return Ablations(parse_ids(spec, NAMES, "ablation"))

    def strategies(self, stats: Stats, gains: Gains) -> Strategies:
        """The strategies of these ablations (see the module's docstring for what each id does)."""
        ids = self.ids
        naive = "A1" in ids
        if "A6" in ids:
            assist = st.Unassisted()
        else:
            assist = st.NaiveAssist() if naive else st.Assist()
        return Strategies(
            approach=NaiveApproach if naive else ApproachMonitor,
            carry=NaiveCarry if naive else CarryMonitor,
            binding=st.Proximity() if "A3" in ids else st.Commitment(),
            rivals=st.NoRivals() if naive or "A2" in ids else st.Rivals(),
            targets=st.Fixed(stats.config.fixed_height, gains.s, gains.s_carry) if naive or "A4" in ids
            else st.Demonstrated(),
            planner=Clipped if "A5" in ids else Planner,
            assist=assist,
        )
