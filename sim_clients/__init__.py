"""ReGuide's MuJoCo world: scenes, demonstrator, composition cells, episode client, backbones."""

import os

# Headless rendering by default (EGL works here with no display); a user's setting wins.
os.environ.setdefault("MUJOCO_GL", "egl")
