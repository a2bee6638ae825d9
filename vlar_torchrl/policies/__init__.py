"""Policies in the TorchRL VLA key convention, and the registry the evaluation runner uses."""

from __future__ import annotations

from .drifting import DriftingExpert
from .expert import ScriptedExpert
from .registry import POLICIES, load_policy_factory, register_policy

__all__ = ["POLICIES", "DriftingExpert", "ScriptedExpert", "load_policy_factory", "register_policy"]
