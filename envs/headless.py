"""Headless rendering set-up for the MuJoCo-rendering environments (Meta-World).

MuJoCo picks its GL backend when it is first imported, from ``MUJOCO_GL``. The benchmark
environments render offscreen, so before anything of ``vlar_torchrl.envs`` imports
``mujoco`` this selects EGL, unless the user chose a backend with ``MUJOCO_GL``. When
``mujoco`` is already loaded (``torchrl.envs`` imports it itself), its GL context class is
switched in place.

Only the environments do this: ``import vlar_torchrl`` or ``import vlar_torchrl.search``
leave ``MUJOCO_GL`` and MuJoCo alone. :mod:`vlar_torchrl.envs` applies it when it is
imported (before any of its modules imports ``mujoco``), and :mod:`.rendering` again.

Examples:
    >>> import os
    >>> configure_headless_rendering()
    >>> "MUJOCO_GL" in os.environ
    True
"""

from __future__ import annotations

import os
import sys

__all__ = ["configure_headless_rendering"]


def configure_headless_rendering() -> None:
    """Select EGL for MuJoCo unless ``MUJOCO_GL`` is set; idempotent, never imports mujoco."""
    if "MUJOCO_GL" in os.environ:
        return  # the user's choice, or already done
    os.environ["MUJOCO_GL"] = "egl"
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    gl_context = sys.modules.get("mujoco.gl_context")
    if gl_context is not None:
        from mujoco.egl import GLContext

        gl_context.GLContext = GLContext
