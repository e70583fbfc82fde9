"""Grounding from images (perception): what fills the side channel when no simulator state is
read. A pure library (numpy, scipy) that the clients call (the simulated episode client, the
robot client) and that the proxy's derivation stage runs off its event loop; it imports
nothing of the proxy, of this repository's simulator or of the robot client (`Camera.from_mujoco`
reads any MuJoCo model's camera).

Modules: `errors` (its one exception, `GroundingError`), `camera` (the one camera model:
intrinsics, pose, back-projection of depth to world points), `segment`
(the table plane and the segments on it, clustered on the image grid), `register` (declared
instances to segments, one to one under gates), `phrases` (spatial phrases that tell identical
instances apart), `detect` (image detectors behind one interface, chosen by a spec string),
`hf` (GroundingDINO and OWLv2 from local `transformers` checkpoints, the ``detector`` extra),
`scene` (the whole registration of one RGB-D view), `refine` (the wrist camera's fixes and the
arrival correction during motion, the hand cut out of a view).
"""

from .camera import Camera, Intrinsics
from .errors import GroundingError

__all__ = ["Camera", "GroundingError", "Intrinsics"]
