"""The grounding's one exception (architecture principle 5): input that the grounding cannot
use, named in the message. Perception raises it for a camera pose that is not a rigid
transform, an image of the wrong shape, an instance no segment registers; the side channel's
parser (`proxy.side_channel`) raises it for a side channel that lacks what guidance needs.
The proxy turns it into a pass-through decision with the message as its cause.

It subclasses `ValueError`: what it reports is a bad value, not a failure of the code."""

from __future__ import annotations


class GroundingError(ValueError):
    """The grounding's input is unusable, or lacks what guidance needs."""
