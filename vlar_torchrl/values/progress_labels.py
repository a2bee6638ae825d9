"""Progress labels for the value network (sec. 3.4): keyframes with visible change, t / (T - 1).

Manipulation trajectories are dense: consecutive frames barely differ. Each demonstration
is down-sampled to the frames where something visibly changed since the previous kept
frame, and kept frame t of T is labelled ``t / (T - 1)`` (the 5th of 10 frames, counting
from 0, gets 5/9). The first and the last frame are always kept, so every demonstration
runs from 0 to 1.

Examples:
    >>> import torch
    >>> from vlar_torchrl.values.progress_labels import keyframes, progress_labels
    >>> states = torch.tensor([[0.0], [0.001], [0.1], [0.1005], [0.3], [0.3002]])
    >>> keyframes(states, min_change=0.05).tolist()
    [0, 2, 5]
    >>> index, label = progress_labels(states, torch.zeros(6, dtype=torch.long), 0.05)
    >>> index.tolist(), label.tolist()
    ([0, 2, 5], [0.0, 0.5, 1.0])
    >>> [round(x, 3) for x in dense_progress_labels(states, torch.zeros(6), 0.05).tolist()]
    [0.0, 0.25, 0.5, 0.667, 0.833, 1.0]
"""

from __future__ import annotations

import torch

__all__ = ["dense_progress_labels", "frame_change", "keyframes", "progress_labels"]


def frame_change(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """How much changed between frames: mean absolute difference per frame.

    Images (uint8) are compared in [0, 1]; states in their own units. ``a`` and ``b``
    broadcast; the result has their shape without the frame dims (all but the first).
    """
    if a.dtype == torch.uint8:
        a, b = a.float() / 255.0, b.float() / 255.0
    diff = (a.float() - b.float()).abs()
    return diff.reshape(diff.shape[0], -1).mean(-1) if diff.dim() > 1 else diff


def keyframes(frames: torch.Tensor, min_change: float) -> torch.Tensor:
    """Indices of one episode's frames ``[n, ...]`` kept for the progress labels.

    Greedy in time: a frame is kept when it differs by at least ``min_change``
    (:func:`frame_change`) from the last kept frame. The first frame is kept; the last
    frame is always kept, replacing the previous kept frame when the two are closer
    than ``min_change`` (the final state must carry label 1).
    """
    n = frames.shape[0]
    if n == 0:
        raise ValueError("an episode without frames has no progress labels")
    if not min_change >= 0:
        raise ValueError(f"min_change must be >= 0, got {min_change}")
    if frames.is_floating_point() and not torch.isfinite(frames).all():
        raise ValueError("frames hold NaN or inf; fix the dataset before labelling it")
    kept = [0]
    # the comparison is against the last *kept* frame, so this is sequential; it runs
    # once per demonstration offline, never in the search
    for i in range(1, n):
        if float(frame_change(frames[i : i + 1], frames[kept[-1]][None])) >= min_change:
            kept.append(i)
    if kept[-1] != n - 1:
        if len(kept) > 1:
            kept[-1] = n - 1
        else:
            kept.append(n - 1)
    return torch.tensor(kept, dtype=torch.long)


def progress_labels(
    frames: torch.Tensor, episode_index: torch.Tensor, min_change: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Keyframes and their progress labels for every episode of a dataset.

    Args:
        frames: ``[n, ...]`` images or states, each episode's rows contiguous, in time order.
        episode_index: ``[n]`` the episode of each row.
        min_change: the visible change between kept frames (see :func:`keyframes`).

    Returns:
        ``(index [m], label [m])``: rows of ``frames`` kept, and ``t / (T - 1)`` for kept
        frame t of its episode's T (an episode with one frame gets label 1).
    """
    episode_index = torch.as_tensor(episode_index).reshape(-1)
    if episode_index.shape[0] != frames.shape[0]:
        raise ValueError(
            f"episode_index has {episode_index.shape[0]} rows but frames has {frames.shape[0]}"
        )
    episodes, counts = torch.unique_consecutive(episode_index, return_counts=True)
    if episodes.unique().numel() != episodes.numel():
        raise ValueError("the rows of an episode are not contiguous; sort them by episode")
    indices, labels = [], []
    start = 0
    for count in counts.tolist():
        kept = keyframes(frames[start : start + count], min_change)
        t = kept.numel()
        labels.append(torch.arange(t) / (t - 1) if t > 1 else torch.ones(1))
        indices.append(kept + start)
        start += count
    return torch.cat(indices), torch.cat(labels).float()


def dense_progress_labels(
    frames: torch.Tensor, episode_index: torch.Tensor, min_change: float
) -> torch.Tensor:
    """A progress label ``[n]`` for every row: :func:`progress_labels` at the keyframes,
    linearly interpolated in time between them (for heads trained on every frame, such
    as the image world model's progress head)."""
    index, label = progress_labels(frames, episode_index, min_change)
    rows = torch.arange(frames.shape[0], dtype=torch.float32)
    kept = index.float()
    if kept.numel() == 1:
        return label.expand(frames.shape[0]).clone()
    # the last keyframe at or before each row is in the row's episode (every episode's
    # first and last frames are keyframes): the line from it to the next keyframe
    j = (torch.searchsorted(kept, rows, right=True) - 1).clamp(0, kept.numel() - 2)
    w = ((rows - kept[j]) / (kept[j + 1] - kept[j])).clamp(0, 1)
    return label[j] + w * (label[j + 1] - label[j])
