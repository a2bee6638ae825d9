"""World models as TorchRL ``ModelBasedEnvBase`` environments (eq. 3 of the paper)."""

from __future__ import annotations

from .simulator import SimulatorTransition, SimulatorWorldModel
from .state_ensemble import StateEnsemble, StateEnsembleConfig, StateEnsembleWorldModel

__all__ = [
    "SimulatorTransition",
    "SimulatorWorldModel",
    "StateEnsemble",
    "StateEnsembleConfig",
    "StateEnsembleWorldModel",
]
