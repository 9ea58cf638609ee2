"""The simulated slave: Pinocchio model of arm + instrument, MuJoCo scene, wrench sensing."""

import os as _os

# Headless rendering: MuJoCo picks its GL backend when it is first imported, so choose before.
_os.environ.setdefault("MUJOCO_GL", "egl")
if _os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    _os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])
