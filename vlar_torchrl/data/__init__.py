"""Reading LeRobot datasets for the components trained on them."""

from __future__ import annotations

from .lerobot_columns import read_columns

__all__ = ["read_columns"]
