"""The ReGuide core: pure numpy geometry and a per-session state machine (no I/O, no clock).

Modules, one concept each: `profiles` (the backbone's action layouts, P1), `kinematics` (the
joint profile's arm), the side channel read by `proxy.side_channel`,
`identity` (G2), `predict` (S2), `commit` (S3), `target` (G3, G4), `transport` (G6, G12),
`carry` (G5, G7), `approach` (S6, G9), `replacement` (the hand-back study), `margins` (the
core's engineering margins), `phases` (the phases, their transitions, the driver contract),
`monitors` (the mechanisms as components), `planner` (the chunks the engine sends itself),
`engine` (Algorithm 1: the state machine that composes them).
"""

from .engine import Decision, GuidanceConfig, GuidanceEngine
from .profiles import PROFILES, DeltaEef, Profile, ProfileError, make

__all__ = ["DeltaEef", "Decision", "GuidanceConfig", "GuidanceEngine", "PROFILES", "Profile", "ProfileError", "make"]
