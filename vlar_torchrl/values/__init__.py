"""Value modules: score a state in ``[0, 1]`` under ``"state_value"`` (sec. 3.4)."""

from __future__ import annotations

from .oracle import OracleRewardValue
from .progress_labels import keyframes, progress_labels
from .progress_value import ProgressValue, ProgressValueConfig

__all__ = [
    "OracleRewardValue",
    "ProgressValue",
    "ProgressValueConfig",
    "keyframes",
    "progress_labels",
]
