"""The engineering margins of the guidance core: the only numbers it uses that are neither a
statistic of the file nor a declared constant of the paper (`stats.constants.MiningConfig`,
read from the file's ``config``). Each is named with its unit and says why it is there.
"""

from __future__ import annotations

CONTACT = 0.005
"""[m] The hand is at an object (P3 near) within this of the object's box: a grounded box is
good to about a millimetre, and the fingertips reach the object before the TCP enters its box."""

LEFT = 0.02
"""[m] After a completed clause the hand has left the previous object once it is this far
outside that object's box (P4 arming): a hand opening over a placed object stays that close."""

HELD_DRIFT = 0.01
"""[m] An object becomes held when its offset to the TCP drifts by less than this between two
observations (with the lift of `onset_height`, P3): tracking noise stays under a few mm."""

HELD_SWING = 0.03
"""[m] A held object stays held while its offset drifts by less than this: a load swinging in
the fingers between two observations is still carried."""

REACH = 0.02
"""[m] ... and while the TCP is within its box grown by the drift tolerance and this: a hand
resting far above a resting object keeps its offset too, without holding it."""

EXIT = 0.02
"""[m] A carry transport first takes the held object this far out of a fixture it is in (G6),
and carries it this high over a fixture in its way (G7): clear of the walls by a finger's width."""

ACCEPT_MIN = 0.005
"""[m] The least radius of the acceptance region Omega_d (G5): demonstrations that all released
at one point would otherwise accept only that point, which no controller lands on exactly."""

ANY_POSTURE = 3.141592653589793
"""[rad] The posture tolerance where no demonstration measured one: every posture is within."""

SAME_BOX = 0.001
"""[m] An entity without a shape descriptor keeps its cached identity (G2) while its box stays
within this: grounding noise must not re-identify it every observation."""

GATE_MOVED = 0.01
"""[m] The grasp-height gate (X1) stands down once the object has moved this far from where it
stood at the gate's first hold: a finger that brushes it moves it a few mm, a push or a tip more."""
