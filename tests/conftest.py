import os

# Before anything imports MuJoCo: render offscreen through EGL (Mesa software on CPU machines).
os.environ.setdefault("MUJOCO_GL", "egl")
