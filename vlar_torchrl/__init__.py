"""vlar-torchrl: test-time reasoning (VLA-Reasoner) for robot policies, built on TorchRL.

Importing the package sets nothing up: the benchmark environments
(:mod:`vlar_torchrl.envs`) configure headless MuJoCo rendering themselves when they are
imported (see :mod:`vlar_torchrl.envs.headless`), so the method's modules
(``vlar_torchrl.search``, ``vlar_torchrl.reasoner``...) never touch ``MUJOCO_GL``.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
