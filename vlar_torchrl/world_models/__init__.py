"""World models as TorchRL ``ModelBasedEnvBase`` environments (eq. 3 of the paper)."""

from __future__ import annotations

from .initial_states import InitialStates
from .pretrained import WORLD_MODEL_FORMATS, load_world_model
from .simulator import SimulatorTransition, SimulatorWorldModel
from .state_ensemble import StateEnsemble, StateEnsembleConfig, StateEnsembleWorldModel

__all__ = [
    "InitialStates",
    "SimulatorTransition",
    "SimulatorWorldModel",
    "StateEnsemble",
    "StateEnsembleConfig",
    "StateEnsembleWorldModel",
    "WORLD_MODEL_FORMATS",
    "load_world_model",
]
