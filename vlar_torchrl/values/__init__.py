"""Value modules: score a state in ``[0, 1]`` under ``"state_value"`` (sec. 3.4)."""

from __future__ import annotations

from .oracle import OracleRewardValue
from .outcome_labels import episode_outcomes, outcome_labels
from .predicted_success import PredictedSuccessValue
from .progress_labels import dense_progress_labels, keyframes, progress_labels
from .progress_value import ProgressValue, ProgressValueConfig

__all__ = [
    "OracleRewardValue",
    "PredictedSuccessValue",
    "ProgressValue",
    "ProgressValueConfig",
    "dense_progress_labels",
    "episode_outcomes",
    "keyframes",
    "outcome_labels",
    "progress_labels",
]
