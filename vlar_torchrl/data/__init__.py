"""Reading LeRobot datasets for the components trained on them."""

from __future__ import annotations

from .lerobot_columns import open_dataset, read_columns, read_images

__all__ = ["open_dataset", "read_columns", "read_images"]
