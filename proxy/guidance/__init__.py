"""The ReGuide core: pure numpy geometry and a per-session state machine (no I/O, no clock).

Modules, one concept each: `profiles` (action layouts), `grounding` (the side channel),
`identity` (G2), `predict` (S2), `commit` (S3), `target` (G3, G4), `transport` (G6, G12),
`engine` (Algorithm 1: triggers, transports, hand-back, budget).
"""

from .engine import Decision, GuidanceConfig, GuidanceEngine
from .profiles import PROFILES, ActionProfile

__all__ = ["ActionProfile", "Decision", "GuidanceConfig", "GuidanceEngine", "PROFILES"]
