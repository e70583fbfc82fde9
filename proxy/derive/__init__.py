"""The side channel derived by the proxy for a client that sends only openpi's keys (images,
state, prompt): `profile` (the client profile: which keys hold what, the cameras' calibration,
the state's layout), `vocabulary` (the instruction parser's words, from the statistics),
`episodes` (episode boundaries from the session itself), `grounding` (the scene registered
from the images in a worker process, `perception.monocular`), `stage` (all of it for one
session: an observation in, a `SideChannel` or the reason there is none out).
"""
