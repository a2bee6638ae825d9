"""vlar-torchrl: test-time reasoning (VLA-Reasoner) for robot policies, built on TorchRL.

The main classes are importable from the package itself: the reasoner, its planners and
their configs, the world models, the values, the prior and the spec that builds a
reasoner from its parts.

Importing the package sets nothing up and imports none of them until one is asked for
(PEP 562's module ``__getattr__``), so ``vlar --help`` stays quick. The benchmark
environments (:mod:`vlar_torchrl.envs`) configure headless MuJoCo rendering themselves
when they are imported (see :mod:`vlar_torchrl.envs.headless`), so the method's modules
never touch ``MUJOCO_GL``.

Example:
    >>> import vlar_torchrl
    >>> vlar_torchrl.HorizonConfig().horizon, vlar_torchrl.VLAReasoner.__name__
    (8, 'VLAReasoner')
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: each exported name -> the module that defines it
_EXPORTS = {
    "VLAReasoner": "vlar_torchrl.reasoner",
    "ReasonerConfig": "vlar_torchrl.reasoner",
    "ReasonerSpec": "vlar_torchrl.components",
    "HorizonPlanner": "vlar_torchrl.search.horizon",
    "HorizonConfig": "vlar_torchrl.search.horizon",
    "MCTSPlanner": "vlar_torchrl.search",
    "MCTSConfig": "vlar_torchrl.search",
    "MPCPlanner": "vlar_torchrl.search.mpc",
    "MPCConfig": "vlar_torchrl.search.mpc",
    "SimulatorWorldModel": "vlar_torchrl.world_models",
    "StateEnsembleWorldModel": "vlar_torchrl.world_models",
    "StateEnsembleConfig": "vlar_torchrl.world_models",
    "ProgressValue": "vlar_torchrl.values",
    "ProgressValueConfig": "vlar_torchrl.values",
    "OracleRewardValue": "vlar_torchrl.values",
    "KDEPrior": "vlar_torchrl.prior",
    "KDEPriorConfig": "vlar_torchrl.prior",
    "GaussianProposal": "vlar_torchrl.gaussian_proposal",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'vlar_torchrl' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # imported once
    return value


def __dir__():
    return sorted(__all__)
