"""Columns of local LeRobot datasets as tensors, rows in (episode, frame) order.

Fitting a prior or a state model needs a few numeric columns of every frame, not the
decoded images, so :func:`read_columns` reads them straight from the dataset's Hugging
Face table. :func:`read_images` decodes one image column into one uint8 tensor. Both take
one dataset folder or several (demonstrations plus the base policy's own rollouts, say):
episodes are then numbered one after the other and tasks are merged by their string.

Examples:
    >>> from vlar_torchrl.data import read_columns
    >>> cols = read_columns(["data/mw-dev", "data/failures"], ["action"])  # doctest: +SKIP
    >>> cols["action"].shape, cols["episode_index"].shape  # doctest: +SKIP
    (torch.Size([36170, 4]), torch.Size([36170]))
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from tqdm.auto import tqdm

__all__ = ["open_dataset", "read_columns", "read_images"]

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


def _roots(roots) -> list[Path]:
    if isinstance(roots, (str, Path)):
        return [Path(roots)]
    roots = [Path(r) for r in roots]
    if not roots:
        raise ValueError("no dataset folder given")
    return roots


def _check_features(dataset, root: Path, features: list[str]) -> None:
    missing = [f for f in features if f not in dataset.meta.features]
    if missing:
        raise KeyError(
            f"the dataset {root} has no feature {missing}; it has {sorted(dataset.meta.features)}"
        )


def _task_names(dataset) -> dict[int, str]:
    return {
        int(i): str(s) for s, i in zip(dataset.meta.tasks.index, dataset.meta.tasks["task_index"])
    }


def _one(root: Path, features: list[str], decode) -> dict:
    dataset = open_dataset(root)
    _check_features(dataset, root, features)
    if decode:
        table = dataset.hf_dataset.select_columns([*features, *_INDEX]).with_format("torch")
        rows = {key: [] for key in (*features, *_INDEX)}
        for row in tqdm(table, desc=f"decode {root.name}", unit="frame", leave=False):
            for key in rows:
                rows[key].append(row[key])
        columns = {
            key: torch.stack(v) if key in features else torch.tensor([int(x) for x in v])
            for key, v in rows.items()
        }
    else:
        table = dataset.hf_dataset.select_columns([*features, *_INDEX]).with_format("numpy")[:]
        columns = {key: torch.as_tensor(table[key]) for key in (*features, *_INDEX)}
    n = columns["episode_index"].numel()
    out = {key: columns[key].reshape(-1).long() for key in _INDEX}
    order = torch.argsort(out["frame_index"], stable=True)
    order = order[torch.argsort(out["episode_index"][order], stable=True)]
    for key in _INDEX:
        out[key] = out[key][order]
    for feature in features:
        value = columns[feature][order]
        out[feature] = value if decode else value.float().reshape(n, -1)
    names = _task_names(dataset)
    out["tasks"] = [names.get(i, f"task {i}") for i in range(max(names, default=-1) + 1)]
    return out


def _merge(parts: list[dict], features: list[str]) -> dict:
    for i, part in enumerate(parts):
        part["dataset_index"] = torch.full_like(part["episode_index"], i)
    if len(parts) == 1:
        return parts[0]
    tasks: list[str] = []
    merged = {key: [] for key in (*features, *_INDEX, "dataset_index")}
    offset = 0
    for part in parts:
        # renumber episodes after the previous datasets', and tasks by their string
        _, episode = torch.unique(part["episode_index"], return_inverse=True)
        remap = []
        for name in part["tasks"]:
            if name not in tasks:
                tasks.append(name)
            remap.append(tasks.index(name))
        merged["episode_index"].append(episode + offset)
        offset += int(episode.max()) + 1 if episode.numel() else 0
        merged["task_index"].append(torch.tensor(remap, dtype=torch.long)[part["task_index"]])
        merged["frame_index"].append(part["frame_index"])
        merged["dataset_index"].append(part["dataset_index"])
        for feature in features:
            merged[feature].append(part[feature])
    shapes = {tuple(t.shape[1:]) for t in merged[features[0]]} if features else set()
    if len(shapes) > 1:
        raise ValueError(
            f"the datasets' {features[0]!r} have different shapes {sorted(shapes)}; "
            "collect them with the same options"
        )
    out = {key: torch.cat(v) for key, v in merged.items()}
    out["tasks"] = tasks
    return out


def read_columns(roots, features: list[str]) -> dict:
    """``features`` of every frame as float tensors ``[n, ...]``, plus the index columns.

    Args:
        roots: a LeRobot dataset folder, or a list of them (read one after the other).
        features: numeric feature names (``"observation.state"``, ``"action"``...).

    Returns a dict with each feature, ``episode_index``, ``frame_index``, ``task_index``
    and ``dataset_index`` (which of ``roots`` the frame is from; int64 ``[n]``), rows
    sorted by (episode, frame), and ``tasks``: the task strings in task-index order.
    """
    return _merge([_one(root, features, decode=False) for root in _roots(roots)], features)


def read_images(roots, feature: str = "observation.image", extra: Sequence[str] = ()) -> dict:
    """Like :func:`read_columns`, with the image column ``feature`` decoded into uint8
    ``[n, 3, H, W]`` (and the numeric columns ``extra`` as float tensors)."""
    parts = []
    for root in _roots(roots):
        part = _one(root, [feature, *extra], decode=True)
        images = part[feature]
        if images.is_floating_point():  # LeRobot gives float images in [0, 1], [C, H, W]
            images = (images * 255).round().to(torch.uint8)
        part[feature] = images
        n = images.shape[0]
        for key in extra:
            part[key] = part[key].float().reshape(n, -1)
        parts.append(part)
    return _merge(parts, [feature, *extra])
