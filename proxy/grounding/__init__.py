"""Grounding from images (perception): what fills the side channel when no simulator state is
read. A library the clients call (the simulated episode client, the robot client); the proxy's
per-request path never imports it.

Modules: `camera` (the pinhole model, back-projection of depth to world points), `segment`
(the table plane and the segments on it, clustered on the image grid), `register` (declared
instances to segments, one to one under gates), `phrases` (spatial phrases that tell identical
instances apart), `detect` (image detectors behind one interface, chosen by a spec string),
`hf` (GroundingDINO and OWLv2 from local `transformers` checkpoints, the ``detector`` extra),
`scene` (the whole registration of one RGB-D view), `refine` (the wrist camera's fixes and the
arrival correction during motion, the hand cut out of a view).
"""

from .camera import Camera, GroundingError

__all__ = ["Camera", "GroundingError"]
