"""Train the progress value network (sec. 3.4) on a LeRobot demonstration dataset.

Each demonstration is reduced to its keyframes (frames with visible change, see
:mod:`vlar_torchrl.values.progress_labels`), kept frame t of T is labelled t / (T - 1),
and a :class:`~vlar_torchrl.values.ProgressValue` is fitted with an MSE loss (eq. 7) on a
split by episode. The run writes into ``<out>.partial`` (its config, periodic checkpoints)
and renames it to ``out`` when finished, with ``model.safetensors``, ``config.json``
(architecture and held-out metrics) and ``train_value_config.json``; the same command
resumes an interrupted run from its last checkpoint.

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
from vlar_torchrl.values import ProgressValue, ProgressValueConfig, progress_labels

from .run_dir import RunDir, TrainingOptions, held_out_episodes

__all__ = ["TrainValueConfig", "auroc", "final_state_auroc", "spearman", "train_value"]

RUN_CONFIG = "train_value_config.json"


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
            the AUROC of the value of their final states for telling the two apart.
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


def final_state_auroc(value: ProgressValue, roots) -> dict:
    """How well ``value`` tells an episode's outcome from its last frame: the AUROC of the
    value of each episode's final state (image or state, what the value reads), the
    positives being the episodes that succeeded (``next.success`` at any frame).

    ``roots``: LeRobot dataset folders of a policy's own rollouts (``vlar collect
    --policy P --keep all``)."""
    if value.config.input == "image":
        cols = read_images(roots, extra=["next.success"])
        frames = cols["observation.image"]
    else:
        cols = read_columns(roots, ["observation.state", "next.success"])
        frames = cols["observation.state"]
    episode = cols["episode_index"]
    success = cols["next.success"].reshape(-1) > 0.5
    ids, inverse = torch.unique(episode, return_inverse=True)

    def per_episode_max(x: torch.Tensor) -> torch.Tensor:
        out = torch.zeros(ids.numel(), dtype=torch.long)
        return out.scatter_reduce(0, inverse, x, reduce="amax", include_self=False)

    last = per_episode_max(torch.arange(episode.numel()))
    won = per_episode_max(success.long()).bool()
    value.eval()
    with torch.no_grad():
        scores = torch.sigmoid(value.logits(frames[last])).reshape(-1)
    return {
        "auroc": auroc(scores, won),
        "episodes": int(ids.numel()),
        "successes": int(won.sum()),
        "mean_value_success": float(scores[won].mean()) if won.any() else float("nan"),
        "mean_value_failure": float(scores[~won].mean()) if (~won).any() else float("nan"),
    }


def _frames(cfg: TrainValueConfig) -> tuple[torch.Tensor, torch.Tensor]:
    if cfg.value.input == "state":
        cols = read_columns(cfg.data, ["observation.state"])
        return cols["observation.state"], cols["episode_index"]
    cols = read_images(cfg.data)
    return cols["observation.image"], cols["episode_index"]


def train_value(cfg: TrainValueConfig, *, progress: bool = True) -> dict:
    """Train (or resume) a progress value; returns metrics, times and the output folder."""
    cfg.validate()
    run = RunDir(cfg.out, cfg.to_json(), RUN_CONFIG)
    t0 = time.perf_counter()
    frames, episode = _frames(cfg)
    min_change = cfg.min_change
    if min_change is None:
        min_change = 0.01 if cfg.value.input == "image" else 0.002
    index, label = progress_labels(frames, episode, min_change)
    x, y, ep = frames[index], label, episode[index]
    held = held_out_episodes(ep, cfg.val_fraction, torch.Generator().manual_seed(cfg.seed))
    val = torch.isin(ep, held)
    x_train, y_train, x_val, y_val = x[~val], y[~val], x[val], y[val]

    torch.manual_seed(cfg.seed)
    model = ProgressValue(cfg.value)
    params = [p for p in model.parameters() if p.requires_grad]
    optim = torch.optim.Adam(params, lr=cfg.lr)
    g = torch.Generator().manual_seed(cfg.seed + 1)

    def loss_fn():
        batch = torch.randint(0, x_train.shape[0], (cfg.batch_size,), generator=g)
        pred = torch.sigmoid(model.logits(x_train[batch])).squeeze(-1)
        return torch.nn.functional.mse_loss(pred, y_train[batch])  # eq. 7

    run.fit(
        model,
        optim,
        g,
        loss_fn,
        steps=cfg.steps,
        checkpoint_every=cfg.checkpoint_every,
        desc="train value",
        progress=progress,
    )
    with torch.no_grad():
        pred = torch.cat([torch.sigmoid(model.logits(c)) for c in x_val.split(1024)]).squeeze(-1)
    metrics = {
        "val_mse": float(torch.mean((pred - y_val) ** 2)),
        "val_spearman": spearman(pred, y_val),
        "train_frames": int(x_train.shape[0]),
        "val_frames": int(x_val.shape[0]),
        "val_episodes": int(held.numel()),
        "keyframes_per_episode": float(index.numel() / torch.unique(ep).numel()),
        "min_change": min_change,
        "seconds": time.perf_counter() - t0,
    }
    if cfg.rollouts:
        metrics["rollouts"] = final_state_auroc(model, cfg.rollouts)
    model.save_pretrained(run.partial, extra={"metrics": metrics})
    return {"out": str(run.finish()), **metrics}
