"""Fitting a KDE prior (eq. 6): action windows, grouping per task, the kernel of each KDE.

:func:`fit_kde` turns offline actions (or flattened chunks of ``H`` actions) into the
tensors a :class:`~vlar_torchrl.prior.KDEPrior` is built from (:class:`FittedKDE`): the
kernel centres of each task, padded to one ``[T, n_max, D]`` tensor, their counts, and each
task's kernel, from a bandwidth rule (``scipy.stats.gaussian_kde``'s Scott or Silverman
factor) or a given bandwidth. :func:`episode_points` cuts episodes into windows of
``chunk_size`` actions and groups them per task; :func:`lerobot_episodes` reads the
actions of a LeRobot dataset without decoding its videos.

Examples:
    >>> import torch
    >>> from vlar_torchrl.prior import KDEPrior, KDEPriorConfig, fit_kde
    >>> actions, config = torch.randn(100, 4), KDEPriorConfig(bandwidth=0.1)
    >>> fitted = fit_kde(actions, config)
    >>> fitted.centres.shape, fitted.counts.tolist(), fitted.kernel.tolist()[0]
    (torch.Size([1, 100, 4]), [100], [0.1, 0.1, 0.1, 0.1])
    >>> prior = KDEPrior(config=config, **fitted.as_kwargs())  # a prior of fitted tensors
    >>> x = torch.zeros(3, 4)
    >>> torch.equal(prior.log_prob(x), KDEPrior(actions, config).log_prob(x))  # = fitting
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import torch

from .config import KDEPriorConfig

__all__ = [
    "FittedKDE",
    "action_windows",
    "check_fitted",
    "episode_points",
    "fit_kde",
    "lerobot_episodes",
    "whitening",
]


def action_windows(
    actions: torch.Tensor, episode_index: torch.Tensor, chunk_size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every window of ``chunk_size`` consecutive actions inside one episode, flattened.

    Args:
        actions: ``[n, A]`` actions, the rows of each episode contiguous and in time order.
        episode_index: ``[n]`` the episode of each row.
        chunk_size: ``H``, the window length.

    Returns:
        ``(windows [m, H * A], start [m])``: window ``j`` is ``actions[start[j] : start[j] + H]``
        flattened time-major; no window crosses an episode boundary.
    """
    if actions.ndim != 2:
        raise ValueError(f"actions must be [n, action_dim], got shape {tuple(actions.shape)}")
    episode_index = torch.as_tensor(episode_index).reshape(-1).to(actions.device)
    if episode_index.shape[0] != actions.shape[0]:
        raise ValueError(
            f"episode_index has {episode_index.shape[0]} rows, actions {actions.shape[0]}"
        )
    if actions.shape[0] == 0:
        raise ValueError("no actions: the dataset is empty")
    episodes, lengths = torch.unique_consecutive(episode_index, return_counts=True)
    if episodes.unique().numel() != episodes.numel():
        raise ValueError(
            "the rows of an episode are not contiguous; sort them by (episode_index, frame_index)"
        )
    short = lengths < chunk_size
    if short.any():
        bad = ", ".join(
            f"episode {e} has {n}"
            for e, n in zip(episodes[short].tolist(), lengths[short].tolist())
        )
        raise ValueError(
            f"chunk_size={chunk_size} is larger than an episode ({bad} actions); lower "
            f"chunk_size to at most {int(lengths.min())} or drop the short episodes"
        )
    if chunk_size == 1:
        return actions, torch.arange(actions.shape[0], device=actions.device)
    n, a = actions.shape
    windows = actions.unfold(0, chunk_size, 1).transpose(1, 2).reshape(-1, chunk_size * a)
    start = torch.arange(n - chunk_size + 1, device=actions.device)
    inside = episode_index[start] == episode_index[start + chunk_size - 1]
    return windows[inside], start[inside]


def check_finite(x: torch.Tensor, what: str, fix: str) -> None:
    if not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).nonzero()[0].tolist()
        raise ValueError(f"{what} holds NaN or inf (first at index {bad}); {fix}")


def fit_kernel(points: torch.Tensor, config: KDEPriorConfig, name: str) -> torch.Tensor:
    """The kernel of one KDE, in float64: std ``[D]`` (diagonal) or Cholesky ``[D, D]``."""
    n, d = points.shape
    rule = config.rule
    if rule is None:
        values = torch.tensor(config.bandwidth_values, dtype=torch.float64)
        a = d // config.chunk_size
        if values.numel() == 1:
            values = values.expand(d)
        elif values.numel() == a and config.chunk_size > 1:
            values = values.repeat(config.chunk_size)
        elif values.numel() != d:
            raise ValueError(
                f"bandwidth has {values.numel()} values, the prior's points have {d} dimensions; "
                f"give one value, {d} values" + (f", or {a}" if config.chunk_size > 1 else "")
            )
        return values.clone()
    factor = n ** (-1.0 / (d + 4)) if rule == "scott" else (n * (d + 2) / 4.0) ** (-1.0 / (d + 4))
    floor = config.min_bandwidth
    if config.covariance == "diagonal":
        return (factor * points.std(dim=0, correction=1)).clamp_min(floor)
    cov = torch.atleast_2d(torch.cov(points.T, correction=1)) * factor**2
    cov = cov + torch.diag((floor**2 - cov.diagonal()).clamp_min(0))
    chol, info = torch.linalg.cholesky_ex(cov)
    if info.item() != 0:
        raise ValueError(
            f"the data covariance of {name} is singular (some dimensions are linear combinations "
            "of others), so covariance='full' has no kernel; use covariance='diagonal'"
        )
    return chol


def group_points(points, config: KDEPriorConfig) -> dict:
    """The points of each KDE, checked: ``{instruction: [n_t, D]}`` with ``per_task``, else
    ``{None: [n, D]}`` (a dict of tasks pooled), all in the first group's floating dtype."""
    if isinstance(points, dict):
        if not points:
            raise ValueError("points is an empty dict: give at least one task's actions")
        groups = {str(k): torch.as_tensor(v) for k, v in points.items()}
        if not config.per_task:
            groups = {None: torch.cat([g.reshape(-1, g.shape[-1]) for g in groups.values()])}
    else:
        if config.per_task:
            raise ValueError(
                "per_task=True needs points as a dict from instruction to actions; pass a "
                "dict, or use KDEPrior.from_lerobot_dataset, or set per_task=False"
            )
        groups = {None: torch.as_tensor(points)}
    dims = set()
    for name, pts in groups.items():
        label = f"points of task {name!r}" if name is not None else "points"
        if pts.ndim != 2:
            raise ValueError(f"{label} must be [n, D], got shape {tuple(pts.shape)}")
        if pts.shape[0] == 0 or pts.shape[1] == 0:
            raise ValueError(f"{label} is empty (shape {tuple(pts.shape)}): nothing to fit")
        if pts.shape[0] < 2:
            raise ValueError(
                f"{label} has {pts.shape[0]} point; a KDE needs at least 2 per task "
                "(give more data, a smaller chunk_size, or per_task=False)"
            )
        check_finite(pts, label, "drop or fix those rows before fitting")
        dims.add(pts.shape[1])
    if len(dims) > 1:
        raise ValueError(f"the tasks' points have different widths {sorted(dims)}")
    (d,) = dims
    if d % config.chunk_size:
        raise ValueError(
            f"points have {d} values, not a multiple of chunk_size={config.chunk_size}; "
            "chunked points are H * action_dim wide"
        )
    first = next(iter(groups.values()))
    dtype = first.dtype if first.is_floating_point() else torch.get_default_dtype()
    return {k: v.to(dtype) for k, v in groups.items()}


@dataclass
class FittedKDE:
    """The tensors of a fitted prior (the constructor arguments of ``KDEPrior``).

    Attributes:
        centres: ``[T, n_max, D]`` the kernel centres of each of the ``T`` KDEs, task
            ``t``'s in rows ``[:counts[t]]`` (zero padding after).
        counts: ``[T]`` the number of centres of each KDE.
        kernel: ``[T, D]`` kernel standard deviations (``covariance="diagonal"``) or
            ``[T, D, D]`` lower Cholesky factors of the kernel covariance (``"full"``), in
            float64 on the CPU.
        tasks: the instruction of each KDE (per-task), else None (one KDE, ``T = 1``).
    """

    centres: torch.Tensor
    counts: torch.Tensor
    kernel: torch.Tensor
    tasks: list[str] | None

    def as_kwargs(self) -> dict:
        return {
            "centres": self.centres,
            "counts": self.counts,
            "kernel": self.kernel,
            "tasks": self.tasks,
        }


def fit_kde(
    points: torch.Tensor | dict[str, torch.Tensor], config: KDEPriorConfig | None = None
) -> FittedKDE:
    """Fit the KDE(s) of eq. (6) on ``points``.

    Args:
        points: ``[n, D]`` actions (or flattened chunks), or a dict from instruction to
            ``[n_t, D]`` (one KDE per instruction with ``per_task``, else all pooled). Kept
            in their floating dtype (float64 stays float64); other dtypes become float32.
        config: how to fit; with ``max_points`` each KDE keeps a random subset of its
            points (drawn with ``config.seed``, in their original order).

    Returns:
        the centres (on the points' device), counts and kernels, and the task names.
    """
    config = KDEPriorConfig() if config is None else config
    config.validate()
    groups = group_points(points, config)
    centres, counts, kernels = [], [], []
    subset = torch.Generator().manual_seed(config.seed)
    for name, pts in groups.items():
        if config.max_points is not None and pts.shape[0] > config.max_points:
            keep = torch.randperm(pts.shape[0], generator=subset)[: config.max_points]
            pts = pts[keep.sort().values.to(pts.device)]
        label = f"task {name!r}" if name is not None else "the data"
        kernels.append(fit_kernel(pts.detach().cpu().double(), config, label))
        centres.append(pts)
        counts.append(pts.shape[0])
    n_max, d = max(counts), centres[0].shape[1]
    padded = centres[0].new_zeros(len(centres), n_max, d)
    for t, pts in enumerate(centres):
        padded[t, : pts.shape[0]] = pts
    return FittedKDE(
        centres=padded,
        counts=torch.tensor(counts),
        kernel=torch.stack(kernels),
        tasks=list(groups) if config.per_task else None,
    )


def check_fitted(config: KDEPriorConfig, fitted: FittedKDE) -> None:
    """Refuse fitted tensors that do not make a prior of ``config``."""
    centres, counts, kernel, tasks = fitted.centres, fitted.counts, fitted.kernel, fitted.tasks
    if not all(isinstance(x, torch.Tensor) for x in (centres, counts, kernel)):
        raise ValueError(
            "KDEPrior needs the data to fit (points), or all the fitted tensors (centres, "
            "counts, kernel); use KDEPrior.fit(points, config) or KDEPrior.from_episodes"
        )
    if not centres.is_floating_point() or centres.ndim != 3 or 0 in centres.shape:
        raise ValueError(
            f"centres must be a floating tensor [T, n_max, D], got {centres.dtype} "
            f"{tuple(centres.shape)}"
        )
    t, n_max, d = centres.shape
    if d % config.chunk_size:
        raise ValueError(
            f"centres have {d} values, not a multiple of chunk_size={config.chunk_size}"
        )
    if tuple(counts.shape) != (t,) or counts.is_floating_point():
        raise ValueError(
            f"counts must be [{t}] integers (centres of each KDE), got {counts.dtype} "
            f"{tuple(counts.shape)}"
        )
    if counts.min() < 1 or counts.max() > n_max:
        raise ValueError(f"counts must lie in [1, {n_max}], got {counts.tolist()}")
    diagonal = config.covariance == "diagonal"
    shape = (t, d) if diagonal else (t, d, d)
    if tuple(kernel.shape) != shape:
        raise ValueError(
            f"kernel must be {list(shape)} for covariance={config.covariance!r} (standard "
            f"deviations{'' if diagonal else ', as lower Cholesky factors'}), got "
            f"{tuple(kernel.shape)}"
        )
    scale = kernel if diagonal else kernel.diagonal(dim1=-2, dim2=-1)
    if not (torch.isfinite(kernel).all() and (scale > 0).all()):
        raise ValueError("kernel must be finite with positive standard deviations")
    if config.per_task != (tasks is not None):
        raise ValueError(
            f"per_task={config.per_task} needs tasks "
            f"{'(one instruction per KDE)' if config.per_task else '= None'}, got {tasks!r}"
        )
    if tasks is not None and (
        len(tasks) != t
        or not all(isinstance(s, str) for s in tasks)
        or len(set(tasks)) != len(tasks)
    ):
        raise ValueError(f"tasks must be {t} distinct instructions, got {tasks!r}")
    if tasks is None and t != 1:
        raise ValueError(f"a prior without tasks has one KDE, the centres hold {t}")


def whitening(
    points: torch.Tensor, kernel: torch.Tensor, counts: torch.Tensor, covariance: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The terms of eq. (6) that depend on the kernel only, in float64 on the CPU.

    Args:
        points: ``[T, n_max, D]`` the kernel centres.
        kernel: ``[T, D]`` standard deviations, or ``[T, D, D]`` lower Cholesky factors ``L``.
        counts: ``[T]`` centres of each KDE.
        covariance: ``"diagonal"`` or ``"full"``.

    Returns:
        ``(whiten, white, log_norm)``: the whitening map (``1 / h`` ``[T, D]``, or ``L^-1``
        ``[T, D, D]``), the whitened centres ``[T, n_max, D]`` and the log normaliser
        ``-log n_t - D/2 log(2 pi) - log det`` ``[T]`` of each KDE.
    """
    k64, d = kernel.detach().cpu().double(), points.shape[-1]
    if covariance == "diagonal":
        whiten = 1.0 / k64  # [T, D]
        white = points.detach().cpu().double() * whiten[:, None, :]
        log_det = k64.log().sum(-1)
    else:
        eye = torch.eye(d, dtype=torch.float64).expand_as(k64)
        whiten = torch.linalg.solve_triangular(k64, eye, upper=False)  # L^-1, [T, D, D]
        white = points.detach().cpu().double() @ whiten.transpose(-1, -2)
        log_det = k64.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    log_norm = -counts.detach().cpu().double().log() - 0.5 * d * math.log(2 * math.pi) - log_det
    return whiten, white, log_norm


def episode_points(
    actions: torch.Tensor,
    episode_index: torch.Tensor,
    config: KDEPriorConfig | None = None,
    *,
    task_index: torch.Tensor | None = None,
    tasks: Sequence[str] | None = None,
) -> torch.Tensor | dict[str, torch.Tensor]:
    """The points to fit on episodes: windows of ``chunk_size`` actions, never crossing an
    episode (:func:`action_windows`); with ``per_task``, grouped by task.

    Args:
        actions: ``[n, A]``, each episode's rows contiguous and in time order.
        episode_index: ``[n]`` the episode of each row.
        config: the fit; with ``per_task``, ``task_index`` and ``tasks`` are required.
        task_index: ``[n]`` the task of each row, an index into ``tasks``.
        tasks: the instruction string of each task index.

    Returns:
        ``[m, H * A]`` windows, or with ``per_task`` a dict from instruction to windows,
        one entry per task present in the data, in task-index order.
    """
    config = KDEPriorConfig() if config is None else config
    config.validate()
    actions = torch.as_tensor(actions)
    windows, start = action_windows(actions, episode_index, config.chunk_size)
    if not config.per_task:
        return windows
    if task_index is None or tasks is None:
        raise ValueError("per_task=True needs task_index (per row) and tasks (the strings)")
    task_index = torch.as_tensor(task_index).reshape(-1).to(start.device)[start]
    present = torch.unique(task_index).tolist()
    if present and (present[0] < 0 or present[-1] >= len(tasks)):
        raise ValueError(f"task_index holds {present}, but only {len(tasks)} tasks are named")
    return {tasks[t]: windows[task_index == t] for t in present}


def lerobot_episodes(root: str | Path, action_key: str = "action") -> dict:
    """The columns :func:`episode_points` needs, read from a local LeRobot (v3) dataset
    folder without decoding images: ``actions``, ``episode_index``, ``task_index`` (rows
    ordered by ``(episode_index, frame_index)``) and ``tasks`` (``dataset.meta.tasks``'s
    strings)."""
    from vlar_torchrl.data import read_columns

    try:
        cols = read_columns(root, [action_key])
    except KeyError as err:
        raise KeyError(f"{err.args[0]}; pass action_key=")
    return {
        "actions": cols[action_key],
        "episode_index": cols["episode_index"],
        "task_index": cols["task_index"],
        "tasks": cols["tasks"],
    }
