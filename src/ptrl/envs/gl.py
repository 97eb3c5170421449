"""The OpenGL backend for offscreen MuJoCo rendering, chosen once before MuJoCo creates a context.

`MUJOCO_GL` (egl if libEGL loads, else osmesa) and `PYOPENGL_PLATFORM` (the same value) are set only
when the user has not set them. Both `make_env(render=True)` and `ptrl.envs.render` import this
module first, so whichever renders first picks the same backend.
"""
from __future__ import annotations

import ctypes.util
import os


def _choose_gl_backend() -> str:
    if "MUJOCO_GL" in os.environ:
        backend = os.environ["MUJOCO_GL"]
    else:
        backend = "egl" if ctypes.util.find_library("EGL") else "osmesa"
        os.environ["MUJOCO_GL"] = backend
    os.environ.setdefault("PYOPENGL_PLATFORM", backend if backend in ("egl", "osmesa") else "")
    return backend


GL_BACKEND = _choose_gl_backend()
