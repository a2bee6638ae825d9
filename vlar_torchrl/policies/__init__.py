"""Policies in the TorchRL VLA key convention, and the registry the evaluation runner uses."""

from __future__ import annotations

from .drifting import DriftingExpert
from .expert import ScriptedExpert
from .lerobot_policy import LeRobotPolicy
from .registry import POLICIES, check_policy_args, load_policy_factory, register_policy

__all__ = [
    "POLICIES",
    "DriftingExpert",
    "LeRobotPolicy",
    "ScriptedExpert",
    "check_policy_args",
    "load_policy_factory",
    "register_policy",
]
