"""Columns of local LeRobot datasets as tensors, rows in (episode, frame) order.

Fitting a prior or a state model needs a few numeric columns of every frame, not the
decoded images, so :func:`read_columns` reads them straight from the dataset's Hugging
Face table. :func:`read_images` decodes one image column into one uint8 tensor: PNG
frames stored in the table, or video (``vlar collect --video``), decoded one episode at a
time with the first of LeRobot's video backends that works here (:func:`video_backend`). Both take
one dataset folder or several (demonstrations plus the base policy's own rollouts, say):
episodes are then numbered one after the other and tasks are merged by their string.

Examples:
    >>> from vlar_torchrl.data import read_columns
    >>> cols = read_columns(["data/mw-dev", "data/failures"], ["action"])  # doctest: +SKIP
    >>> cols["action"].shape, cols["episode_index"].shape  # doctest: +SKIP
    (torch.Size([36170, 4]), torch.Size([36170]))
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Sequence

import torch
from tqdm.auto import tqdm

__all__ = [
    "DamagedDatasetError",
    "check_dataset_files",
    "open_dataset",
    "read_columns",
    "read_images",
    "video_backend",
]

_INDEX = ("episode_index", "frame_index", "task_index")


class DamagedDatasetError(ValueError):
    """A LeRobot dataset folder whose files are missing or unreadable."""


def _damaged(root: Path, path: Path, what: str) -> DamagedDatasetError:
    return DamagedDatasetError(
        f"the dataset {root} is damaged: {path} {what}. Collect it again: delete {root} "
        f"and run the same `vlar collect --out {root}` (or collect into a new folder; "
        "`vlar collect --append` adds episodes to an intact dataset only)"
    )


def _parquet_rows(root: Path, path: Path) -> int:
    """The row count of a parquet file of the dataset, or an error naming the file."""
    import pyarrow.parquet as pq

    if not path.is_file():
        raise _damaged(root, path, "is missing")
    try:
        return pq.read_metadata(path).num_rows
    except Exception as err:  # ArrowInvalid, OSError: a truncated or overwritten file
        raise _damaged(root, path, f"is not a readable parquet file, truncated or corrupt ({err})")


def check_dataset_files(root: str | Path) -> None:
    """Check that the files of the LeRobot (v3) dataset folder ``root`` are there and
    readable before LeRobot opens it: ``meta/info.json``, ``meta/tasks.parquet``, the
    episode tables ``meta/episodes/``, and every data (and video) file they name, whose
    row counts must add up to the frames ``info.json`` declares. Without this, LeRobot
    takes a missing file for a dataset to download and fails with "Cannot reach
    huggingface.co".

    Raises:
        FileNotFoundError: no ``meta/info.json``: not a dataset folder.
        DamagedDatasetError: a file is missing, truncated or corrupt (the error names it).
    """
    import json

    import pyarrow.parquet as pq

    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise FileNotFoundError(
            f"{root} is not a LeRobot dataset folder (no meta/info.json); pass the folder "
            "that `vlar collect` wrote"
        )
    try:
        info = json.loads(info_path.read_text())
        data_path, frames = info["data_path"], int(info["total_frames"])
        video_path = info.get("video_path")
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise _damaged(root, info_path, f"is not a valid LeRobot info file ({err})")
    _parquet_rows(root, root / "meta" / "tasks.parquet")
    tables = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not tables:
        raise _damaged(root, root / "meta" / "episodes", "holds no episode table")
    files = set()
    for table in tables:
        _parquet_rows(root, table)
        try:
            episodes = pq.read_table(table).to_pydict()
        except Exception as err:
            raise _damaged(root, table, f"is not a readable parquet file ({err})")
        for chunk, index in zip(episodes["data/chunk_index"], episodes["data/file_index"]):
            files.add(data_path.format(chunk_index=chunk, file_index=index))
        for column in episodes:
            if video_path and column.startswith("videos/") and column.endswith("/chunk_index"):
                key = column[len("videos/") : -len("/chunk_index")]
                for chunk, index in zip(episodes[column], episodes[f"videos/{key}/file_index"]):
                    path = root / video_path.format(
                        video_key=key, chunk_index=chunk, file_index=index
                    )
                    if not path.is_file():
                        raise _damaged(root, path, "is missing")
    rows = sum(_parquet_rows(root, root / name) for name in sorted(files))
    if rows != frames:
        raise _damaged(
            root,
            root / "data",
            f"holds {rows} frames where meta/info.json declares {frames}",
        )


_BACKEND: list[str] = []  # the backend video_backend() chose, once per process


def video_backend() -> str:
    """The LeRobot video backend that decodes here: ``"torchcodec"`` (LeRobot's default)
    where its FFmpeg libraries load, else ``"pyav"`` (PyAV bundles its own FFmpeg).

    LeRobot picks torchcodec whenever the package is installed, and it then fails at the
    first decoded frame where FFmpeg's shared libraries are missing; trying to load it
    once tells the two apart.
    """
    if not _BACKEND:
        try:
            import torchcodec.decoders  # noqa: F401  (loads libtorchcodec and FFmpeg)

            _BACKEND.append("torchcodec")
        except Exception:  # ImportError, or RuntimeError "Could not load libtorchcodec"
            _BACKEND.append("pyav")
    return _BACKEND[0]


def open_dataset(root: str | Path):
    """The ``LeRobotDataset`` of a local folder, offline, or a clear error (see
    :func:`check_dataset_files`)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    check_dataset_files(root)
    return LeRobotDataset(f"local/{root.name}", root=root, video_backend=video_backend())


def dataset_episodes(root: str | Path) -> int:
    """The episodes a local LeRobot dataset holds (its ``meta/info.json``), without
    reading its frames: what tells a dataset grown by ``--append`` from the one a model
    was trained on."""
    # by hand: LeRobotDatasetMetadata loads every episode table too, and on a missing
    # file it creates meta/ and pulls the metadata from the Hub
    info = Path(root) / "meta" / "info.json"
    try:
        return int(json.loads(info.read_text())["total_episodes"])
    except (OSError, ValueError, KeyError) as e:
        raise DamagedDatasetError(
            f"{root} is not a readable LeRobot dataset ({info}: {e}); collect it again"
        ) from e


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


def _video_frames(dataset, root: Path, feature: str, episodes, timestamps) -> torch.Tensor:
    """The frames of video ``feature`` at rows (``episodes``, ``timestamps``), in row order,
    decoded one episode (one run through its video) at a time."""
    from lerobot.datasets.video_utils import decode_video_frames

    frames = [None] * len(episodes)
    by_episode: dict[int, list[int]] = {}
    for row, episode in enumerate(episodes):
        by_episode.setdefault(int(episode), []).append(row)
    for episode, rows in tqdm(by_episode.items(), desc=f"video {root.name}", leave=False):
        offset = float(dataset.meta.episodes[episode][f"videos/{feature}/from_timestamp"])
        path = root / dataset.meta.get_video_file_path(episode, feature)
        stamps = [offset + float(timestamps[r]) for r in rows]
        with warnings.catch_warnings():  # torchvision's notice that it moves to torchcodec
            warnings.filterwarnings("ignore", message=".*video decoding and encoding.*")
            decoded = decode_video_frames(path, stamps, dataset.tolerance_s, video_backend())
        for r, frame in zip(rows, decoded):
            frames[r] = frame
    return torch.stack(frames) if frames else torch.zeros(0, 3, 1, 1)


def _one(root: Path, features: list[str], decode) -> dict:
    dataset = open_dataset(root)
    _check_features(dataset, root, features)
    videos = [f for f in features if decode and dataset.meta.features[f]["dtype"] == "video"]
    if videos:
        # video frames are not in the table: decode them from the episodes' files
        stored = [f for f in features if f not in videos]
        table = dataset.hf_dataset.select_columns([*stored, *_INDEX, "timestamp"])
        table = table.with_format("numpy")[:]
        columns = {key: torch.as_tensor(table[key]) for key in (*stored, *_INDEX)}
        for feature in videos:
            columns[feature] = _video_frames(
                dataset, root, feature, table["episode_index"], table["timestamp"]
            )
    elif decode:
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
