"""The simulated lab: a MuJoCo world of fine-grained objects, a PiPER-like arm and two cameras."""

import os

# MuJoCo chooses its OpenGL backend at import. Without a display (a server, CI, ssh) only EGL
# works, and its default (GLFW) fails at the first render with a cryptic FatalError.
if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
    os.environ.setdefault("MUJOCO_GL", "egl")
