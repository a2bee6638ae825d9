"""Value modules: score a state in ``[0, 1]`` under ``"state_value"`` (sec. 3.4)."""

from __future__ import annotations

from .oracle import OracleRewardValue

__all__ = ["OracleRewardValue"]
