"""Train the progress value network (sec. 3.4) on LeRobot demonstrations.

Each demonstration is reduced to its keyframes (frames with visible change, see
:mod:`vlar_torchrl.values.progress_labels`), kept frame t of T is labelled t / (T - 1), and
a :class:`~vlar_torchrl.values.ProgressValue` is fitted with an MSE loss (eq. 7). Train and
held-out data are split by episode. With ``rollouts``, the report gives the AUROC of the
final outcome read from the value of the state at 0%, 25%, 50% and 75% of each rollout
episode, and at its last state. The run writes into ``<out>.partial`` (its config,
periodic checkpoints) and renames it to ``out`` when finished, with ``model.safetensors``,
``config.json`` (architecture and held-out metrics) and ``train_value_config.json``; the
same command resumes an interrupted run from its last checkpoint.

Examples:
    >>> from vlar_torchrl.trainers.value import TrainValueConfig
    >>> TrainValueConfig().value.input
    'state'
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from vlar_torchrl.data import read_columns, read_images
from vlar_torchrl.values import (
    ProgressValue,
    ProgressValueConfig,
    episode_outcomes,
    progress_labels,
)

from .run_dir import RunDir, TrainingOptions, held_out_episodes

__all__ = [
    "FRACTIONS",
    "TrainValueConfig",
    "auroc",
    "final_state_auroc",
    "outcome_aurocs",
    "spearman",
    "train_value",
]

RUN_CONFIG = "train_value_config.json"
#: where in each rollout episode the report reads the value (share of its frames)
FRACTIONS = (0.0, 0.25, 0.5, 0.75)


@dataclass
class TrainValueConfig(TrainingOptions):
    """A value-network training run (plus :class:`TrainingOptions`).

    Attributes:
        data: the LeRobot dataset folder (as written by ``vlar collect``).
        out: the folder of the trained value (must not exist, unless resuming).
        value: the architecture (state or image input, encoder).
        min_change: visible change between kept frames (mean absolute difference; images
            in [0, 1]); ``None``: 0.01 for images, 0.002 for states.
        rollouts: LeRobot datasets of the base policy's own episodes, successes and
            failures (``vlar collect --policy P --keep all``); when given, the report adds
            the AUROC of the value for telling the two apart, read at their final states
            and at :data:`FRACTIONS` of each episode.
    """

    data: Path = Path("data/mw-dev")
    out: Path = Path("runs/value")
    value: ProgressValueConfig = field(default_factory=ProgressValueConfig)
    min_change: float | None = None
    rollouts: tuple[Path, ...] = ()

    def validate(self) -> None:
        self.value.validate()
        self.validate_training()


def _ranks(x: torch.Tensor) -> torch.Tensor:
    """Ranks from 0 of a 1-D tensor, ties getting their average rank."""
    order = torch.argsort(x, stable=True)
    r = torch.empty_like(x, dtype=torch.float64)
    r[order] = torch.arange(x.numel(), dtype=torch.float64)
    values, inverse = torch.unique(x, return_inverse=True)
    sums = torch.zeros(values.numel(), dtype=torch.float64).index_add_(0, inverse, r)
    counts = torch.bincount(inverse, minlength=values.numel()).double()
    return (sums / counts)[inverse]


def spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    """Spearman's rank correlation of two 1-D tensors (ties get their average rank)."""
    ra, rb = _ranks(a.reshape(-1)), _ranks(b.reshape(-1))
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denom = math.sqrt(float((ra * ra).sum() * (rb * rb).sum()))
    return float((ra * rb).sum() / denom) if denom > 0 else float("nan")


def auroc(scores: torch.Tensor, labels: torch.Tensor) -> float:
    """Area under the ROC curve of ``scores`` for boolean ``labels`` (the Mann-Whitney
    U statistic over both classes, ties counting one half); NaN without both classes."""
    labels = labels.reshape(-1).bool()
    pos, neg = int(labels.sum()), int((~labels).sum())
    if pos == 0 or neg == 0:
        return float("nan")
    ranks = _ranks(scores.reshape(-1).double()) + 1
    return float((ranks[labels].sum() - pos * (pos + 1) / 2) / (pos * neg))


def outcome_aurocs(
    value: ProgressValue,
    frames: torch.Tensor,
    episode: torch.Tensor,
    success: torch.Tensor,
    fractions: tuple[float, ...] = FRACTIONS,
) -> dict:
    """How well ``value`` tells an episode's outcome from one of its states.

    For each episode (rows of ``frames`` contiguous per episode, in time order), the
    value is read at its frame ``floor(f * n)`` of ``n`` for each ``f`` of ``fractions``
    and at its last frame; the positives are the episodes that succeed (``success`` at
    any frame). Returns ``auroc`` (last frame), ``auroc_at`` (``{"0%": ..., "25%": ...}``),
    the counts, and the mean last-frame value of successes and of failures.

    Example:
        >>> import torch
        >>> from vlar_torchrl.values import ProgressValue, ProgressValueConfig
        >>> value = ProgressValue(ProgressValueConfig(state_dim=1))
        >>> frames = torch.tensor([[0.0], [1.0], [0.0], [-1.0]])
        >>> report = outcome_aurocs(value, frames, torch.tensor([0, 0, 1, 1]),
        ...                         torch.tensor([0, 1, 0, 0]), fractions=(0.0,))
        >>> report["auroc_at"]["0%"], report["episodes"], report["successes"]
        (0.5, 2, 1)
    """
    episode = torch.as_tensor(episode).reshape(-1)
    won = episode_outcomes(success, episode)
    ids, counts = torch.unique_consecutive(episode, return_counts=True)
    first = torch.cumsum(counts, 0) - counts
    won = won[first]
    picks = {f"{round(100 * f)}%": first + (f * counts).floor().long() for f in fractions}
    picks["last"] = first + counts - 1
    rows = torch.cat(list(picks.values()))
    value.eval()
    with torch.no_grad():
        scores = torch.cat([torch.sigmoid(value.logits(frames[c])) for c in rows.split(1024)])
    scores = scores.reshape(len(picks), ids.numel())
    at = {name: auroc(scores[i], won) for i, name in enumerate(picks) if name != "last"}
    last = scores[-1]
    return {
        "auroc": auroc(last, won),
        "auroc_at": at,
        "episodes": int(ids.numel()),
        "successes": int(won.sum()),
        "mean_value_success": float(last[won].mean()) if won.any() else float("nan"),
        "mean_value_failure": float(last[~won].mean()) if (~won).any() else float("nan"),
    }


def _read(value: ProgressValueConfig, roots, success: bool = False):
    """The frames the value reads (under ``"frames"``), the index columns and, with
    ``success``, ``next.success``."""
    extra = ["next.success"] if success else []
    if value.input == "image":
        cols = read_images(roots, extra=extra)
        cols["frames"] = cols["observation.image"]
    else:
        cols = read_columns(roots, ["observation.state", *extra])
        cols["frames"] = cols["observation.state"]
    return cols


def final_state_auroc(value: ProgressValue, roots, fractions: tuple[float, ...] = FRACTIONS):
    """:func:`outcome_aurocs` of every episode of ``roots``: LeRobot dataset folders of a
    policy's own rollouts (``vlar collect --policy P --keep all``)."""
    cols = _read(value.config, roots, success=True)
    return outcome_aurocs(
        value, cols["frames"], cols["episode_index"], cols["next.success"], fractions
    )


def _progress_data(cfg: TrainValueConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
    """The demonstrations' keyframes, their progress labels and episodes (sec. 3.4)."""
    cols = _read(cfg.value, cfg.data)
    frames, episode = cols["frames"], cols["episode_index"]
    min_change = cfg.min_change
    if min_change is None:
        min_change = 0.01 if cfg.value.input == "image" else 0.002
    index, label = progress_labels(frames, episode, min_change)
    ep = episode[index]
    info = {
        "keyframes_per_episode": float(index.numel() / torch.unique(ep).numel()),
        "min_change": min_change,
    }
    return frames[index], label, ep, info


def train_value(cfg: TrainValueConfig, *, progress: bool = True) -> dict:
    """Train (or resume) a progress value; returns metrics, times and the folder."""
    cfg.validate()
    if cfg.rollouts:  # rollouts of other features than the data's: refused before the run
        _read(cfg.value, [cfg.data, *cfg.rollouts])
    run = RunDir.for_config(cfg, RUN_CONFIG, data=(cfg.data, *cfg.rollouts))
    t0 = time.perf_counter()
    x, y, ep, info = _progress_data(cfg)
    held = held_out_episodes(ep, cfg.val_fraction, torch.Generator().manual_seed(cfg.seed))
    val = torch.isin(ep, held)
    x_train, y_train, x_val, y_val = x[~val], y[~val], x[val], y[val]

    torch.manual_seed(cfg.seed)
    model = ProgressValue(cfg.value)
    if cfg.value.normalize_state:
        model.set_state_normalization(x_train)
    params = [p for p in model.parameters() if p.requires_grad]
    optim = torch.optim.Adam(params, lr=cfg.lr)
    g = torch.Generator().manual_seed(cfg.seed + 1)

    def loss_fn():
        batch = torch.randint(0, x_train.shape[0], (cfg.batch_size,), generator=g)
        logits = model.logits(x_train[batch]).squeeze(-1)
        return torch.nn.functional.mse_loss(torch.sigmoid(logits), y_train[batch])  # eq. 7

    run.fit(model, optim, g, loss_fn, cfg, desc="train value", progress=progress)
    with torch.no_grad():
        pred = torch.cat([torch.sigmoid(model.logits(c)) for c in x_val.split(1024)]).squeeze(-1)
    metrics = {
        "val_mse": float(torch.mean((pred - y_val) ** 2)),
        "val_spearman": spearman(pred, y_val),
        "train_frames": int(x_train.shape[0]),
        "val_frames": int(x_val.shape[0]),
        "val_episodes": int(held.numel()),
        **info,
        "seconds": time.perf_counter() - t0,
    }
    if cfg.rollouts:
        metrics["rollouts"] = {"held_out": True, **final_state_auroc(model, cfg.rollouts)}
    model.save_pretrained(run.partial, extra={"metrics": metrics})
    return {"out": str(run.finish()), **metrics}
