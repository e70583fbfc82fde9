"""ReGuide's robot client: a UFACTORY xArm6 with two RealSense D435i cameras, driven at 10 Hz
through the proxy, with a safety layer below the wrapper, and its MuJoCo twin."""

import os

# Headless rendering for the twin by default (EGL works with no display); a user's setting wins.
os.environ.setdefault("MUJOCO_GL", "egl")
