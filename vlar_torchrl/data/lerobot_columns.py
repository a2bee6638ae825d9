"""Columns of a local LeRobot dataset as tensors, rows in (episode, frame) order.

Fitting a prior or a state value needs a few numeric columns of every frame, not the
decoded images, so this reads them straight from the dataset's Hugging Face table.

Examples:
    >>> from vlar_torchrl.data import read_columns
    >>> cols = read_columns("data/mw-dev", ["action"])  # doctest: +SKIP
    >>> cols["action"].shape, cols["episode_index"].shape  # doctest: +SKIP
    (torch.Size([30729, 4]), torch.Size([30729]))
"""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["open_dataset", "read_columns"]

_INDEX = ("episode_index", "frame_index", "task_index")


def open_dataset(root: str | Path):
    """The ``LeRobotDataset`` of a local folder, offline, or a clear error."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(
            f"{root} is not a LeRobot dataset folder (no meta/info.json); pass the folder "
            "that `vlar collect` wrote"
        )
    return LeRobotDataset(f"local/{root.name}", root=root)


def read_columns(root: str | Path, features: list[str]) -> dict:
    """``features`` of every frame as float tensors ``[n, ...]``, plus the index columns.

    Returns a dict with each feature, ``episode_index``, ``frame_index``, ``task_index``
    (int64 ``[n]``), rows sorted by (episode, frame), and ``tasks``: the task strings in
    task-index order.
    """
    dataset = open_dataset(root)
    missing = [f for f in features if f not in dataset.meta.features]
    if missing:
        raise KeyError(
            f"the dataset has no feature {missing}; it has {sorted(dataset.meta.features)}"
        )
    table = dataset.hf_dataset.select_columns([*features, *_INDEX]).with_format("numpy")[:]
    n = len(table["episode_index"])
    out = {key: torch.as_tensor(table[key]).reshape(-1).long() for key in _INDEX}
    order = torch.argsort(out["frame_index"], stable=True)
    order = order[torch.argsort(out["episode_index"][order], stable=True)]
    for key in _INDEX:
        out[key] = out[key][order]
    for feature in features:
        out[feature] = torch.as_tensor(table[feature]).float().reshape(n, -1)[order]
    names = {
        int(i): str(s) for s, i in zip(dataset.meta.tasks.index, dataset.meta.tasks["task_index"])
    }
    out["tasks"] = [names.get(i, f"task {i}") for i in range(max(names, default=-1) + 1)]
    return out
