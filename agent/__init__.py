"""UBP2 agent worker: environments, rendering, the algorithm and its feedback sources."""

import os

# MuJoCo picks its OpenGL backend when it is first imported; EGL renders offscreen with
# Mesa's software rasteriser on machines without a GPU or display.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
