"""vlar-torchrl: test-time reasoning (VLA-Reasoner) for robot policies, built on TorchRL.

Importing the package configures headless MuJoCo rendering: EGL, unless the user chose a
backend with ``MUJOCO_GL``. ``torchrl.envs`` imports ``mujoco`` itself, and MuJoCo picks
its GL backend when first imported, so when ``mujoco`` is already loaded the backend is
switched in place.
"""

from __future__ import annotations

import os
import sys


def _configure_headless_rendering() -> None:
    if "MUJOCO_GL" in os.environ:
        return  # the user's choice
    os.environ["MUJOCO_GL"] = "egl"
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    gl_context = sys.modules.get("mujoco.gl_context")
    if gl_context is not None:
        from mujoco.egl import GLContext

        gl_context.GLContext = GLContext


_configure_headless_rendering()

__version__ = "0.1.0"

__all__ = ["__version__"]
