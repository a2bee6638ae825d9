"""Reading LeRobot datasets for the components trained on them."""

from __future__ import annotations

from .lerobot_columns import (
    DamagedDatasetError,
    check_dataset_files,
    dataset_episodes,
    open_dataset,
    read_columns,
    read_images,
    video_backend,
)

__all__ = [
    "DamagedDatasetError",
    "check_dataset_files",
    "dataset_episodes",
    "open_dataset",
    "read_columns",
    "read_images",
    "video_backend",
]
