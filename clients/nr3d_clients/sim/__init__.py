"""The simulated Koch-style arm: MJCF (arm_model), physics + cameras (env), tasks, scripted expert, recorder, CLI.

MuJoCo picks its OpenGL backend when it is first imported; with no display, default to headless EGL (an explicit
MUJOCO_GL, e.g. osmesa or glfw, still wins).
"""

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
