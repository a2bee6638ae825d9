"""Train the value network (sec. 3.4) on LeRobot datasets, to one of two targets.

* ``target="progress"`` (the paper's, the default): each demonstration is reduced to its
  keyframes (frames with visible change, see :mod:`vlar_torchrl.values.progress_labels`),
  kept frame t of T is labelled t / (T - 1), and a
  :class:`~vlar_torchrl.values.ProgressValue` is fitted with an MSE loss (eq. 7).
* ``target="outcome"``: every frame of the demonstrations *and* of the base policy's own
  rollouts (``rollouts``: successes and failures) is labelled with its discounted
  Monte-Carlo return of success (:mod:`vlar_torchrl.values.outcome_labels`: ``gamma **
  (T_s - t)`` before the first success at ``T_s``, 1 after it, 0 in a failed episode), and
  the same network is fitted with a binary cross-entropy on its logit. With
  ``reward_weight`` w > 0 the label is a success classifier with a progress term:
  ``(1 - w) * return + w * r(s) / reward_scale``, where ``r(s)`` is the shaped reward
  the dataset recorded for reaching the frame's state (``next.reward`` of the frame
  before, :func:`~vlar_torchrl.values.outcome_labels.state_rewards`).

Both split train and held-out data by episode. With ``rollouts``, the report gives the
AUROC of the final outcome read from the value of the state at 0%, 25%, 50% and 75% of
each (held-out) rollout episode, and at its last state. The run writes into
``<out>.partial`` (its config, periodic checkpoints) and renames it to ``out`` when
finished, with ``model.safetensors``, ``config.json`` (architecture and held-out
metrics) and ``train_value_config.json``; the same command
resumes an interrupted run from its last checkpoint.

Examples:
    >>> from vlar_torchrl.trainers.value import TrainValueConfig
    >>> TrainValueConfig().value.input, TrainValueConfig().target
    ('state', 'progress')
    >>> TrainValueConfig(target="outcome").validate()
    Traceback (most recent call last):
    ...
    ValueError: target "outcome" learns from the base policy's successes and failures: ...
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch

from vlar_torchrl.data import read_columns, read_images
from vlar_torchrl.values import (
    ProgressValue,
    ProgressValueConfig,
    episode_outcomes,
    outcome_labels,
    progress_labels,
)
from vlar_torchrl.values.outcome_labels import DEFAULT_GAMMA, state_rewards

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
TARGETS = ("progress", "outcome")
#: where in each rollout episode the report reads the value (share of its frames)
FRACTIONS = (0.0, 0.25, 0.5, 0.75)
NEEDS_ROLLOUTS = (
    'target "outcome" learns from the base policy\'s successes and failures: collect its '
    "episodes with `vlar collect --policy P --keep all --out DIR` and pass --rollouts DIR"
)


@dataclass
class TrainValueConfig(TrainingOptions):
    """A value-network training run (plus :class:`TrainingOptions`).

    Attributes:
        data: the LeRobot dataset folder (as written by ``vlar collect``).
        out: the folder of the trained value (must not exist, unless resuming).
        value: the architecture (state or image input, encoder).
        min_change: visible change between kept frames (mean absolute difference; images
            in [0, 1]); ``None``: 0.01 for images, 0.002 for states. ``progress`` only.
        rollouts: LeRobot datasets of the base policy's own episodes, successes and
            failures (``vlar collect --policy P --keep all``); when given, the report adds
            the AUROC of the value for telling the two apart, read at their final states
            and at :data:`FRACTIONS` of each episode. ``outcome`` trains on them too.
        target: the label: ``"progress"`` (sec. 3.4's t / (T - 1) on the demonstrations'
            keyframes, MSE) or ``"outcome"`` (the discounted return of success on every
            frame of ``data`` and ``rollouts``, binary cross-entropy; it needs rollouts
            with failures).
        gamma: the discount of ``outcome`` (see
            :data:`~vlar_torchrl.values.outcome_labels.DEFAULT_GAMMA` for the choice).
        reward_weight: w in ``[0, 1]``, the share of the label that is the state's shaped
            reward (``outcome`` only; 0: the return of success alone). The return tells
            successes from failures; the reward ranks nearby states, such as the search's
            sibling candidates, whose returns are alike.
        reward_scale: the reward that means done (Meta-World's: 10), as the oracle's.
    """

    data: Path = Path("data/mw-dev")
    out: Path = Path("runs/value")
    value: ProgressValueConfig = field(default_factory=ProgressValueConfig)
    min_change: float | None = None
    rollouts: tuple[Path, ...] = ()
    target: Literal["progress", "outcome"] = "progress"
    gamma: float = DEFAULT_GAMMA
    reward_weight: float = 0.0
    reward_scale: float = 10.0

    def validate(self) -> None:
        self.value.validate()
        self.validate_training()
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {self.target!r}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if self.target == "outcome" and not self.rollouts:
            raise ValueError(NEEDS_ROLLOUTS)
        if not 0.0 <= self.reward_weight <= 1.0:
            raise ValueError(f"reward_weight must be in [0, 1], got {self.reward_weight}")
        if self.reward_weight and self.target != "outcome":
            raise ValueError(
                "reward_weight mixes the shaped reward into the outcome label: use it with "
                "--target outcome"
            )
        if not (self.reward_scale > 0 and math.isfinite(self.reward_scale)):
            raise ValueError(f"reward_scale must be a finite number > 0, got {self.reward_scale}")

    def to_json(self) -> dict:
        """The options as JSON; a ``progress`` run leaves out ``target`` and ``gamma``, so
        its saved options are those of the runs before them (and resume across)."""
        out = super().to_json()
        if self.target == "progress" and self.gamma == DEFAULT_GAMMA:
            del out["target"], out["gamma"]
        if self.reward_weight == 0.0 and self.reward_scale == 10.0:  # as runs before them
            del out["reward_weight"], out["reward_scale"]
        return out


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


def _read(value: ProgressValueConfig, roots, success: bool = False, reward: bool = False):
    """The frames the value reads (under ``"frames"``), the index columns and, with
    ``success`` (``reward``), ``next.success`` (``next.reward``)."""
    extra = (["next.success"] if success else []) + (["next.reward"] if reward else [])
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


def _check_failures(cfg: TrainValueConfig) -> None:
    """``outcome`` needs a failed rollout episode: there is nothing to tell successes from
    otherwise (read from the ``next.success`` column alone, before the run starts)."""
    cols = read_columns(list(cfg.rollouts), ["next.success"])
    won = episode_outcomes(cols["next.success"].reshape(-1) > 0.5, cols["episode_index"])
    if bool(won.all()):
        raise ValueError(
            f"the rollouts {', '.join(str(r) for r in cfg.rollouts)} hold no failed episode; "
            + NEEDS_ROLLOUTS
            + " (the default --keep successes drops every failure)"
        )


def _outcome_data(cfg: TrainValueConfig) -> dict:
    """Every frame of ``data`` and ``rollouts`` (``"frames"``) with its outcome label
    (``"label"``), its episode and whether it is a rollout's (``"rollout"``)."""
    mixed = cfg.reward_weight > 0
    cols = _read(cfg.value, [cfg.data, *cfg.rollouts], success=True, reward=mixed)
    cols["success"] = cols["next.success"].reshape(-1) > 0.5
    cols["label"] = outcome_labels(cols["success"], cols["episode_index"], cfg.gamma)
    if mixed:
        w = cfg.reward_weight
        shaped = state_rewards(cols["next.reward"], cols["episode_index"], cfg.reward_scale)
        cols["label"] = (1.0 - w) * cols["label"] + w * shaped
    cols["rollout"] = cols["dataset_index"] > 0
    return cols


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
    """Train (or resume) a value to ``cfg.target``; returns metrics, times and the folder."""
    cfg.validate()
    outcome = cfg.target == "outcome"
    if outcome:
        _check_failures(cfg)
    run = RunDir.for_config(cfg, RUN_CONFIG, data=(cfg.data, *cfg.rollouts))
    t0 = time.perf_counter()
    if outcome:
        cols = _outcome_data(cfg)
        x, y, ep = cols["frames"], cols["label"], cols["episode_index"]
        info = {"target": "outcome", "gamma": cfg.gamma, "reward_weight": cfg.reward_weight}
    else:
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
        if outcome:
            # labels in [0, 1]: the cross-entropy keeps its gradient where a saturated
            # sigmoid under an MSE would lose it (a confident wrong value on a failure)
            loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, y_train[batch])
        else:
            loss = torch.nn.functional.mse_loss(torch.sigmoid(logits), y_train[batch])  # eq. 7
        return loss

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
    if outcome:
        # the held-out rollout episodes only: the others were trained on
        keep = val & cols["rollout"]
        metrics["rollouts"] = {
            "held_out": True,
            **outcome_aurocs(model, x[keep], ep[keep], cols["success"][keep]),
        }
    elif cfg.rollouts:
        metrics["rollouts"] = {"held_out": True, **final_state_auroc(model, cfg.rollouts)}
    model.save_pretrained(run.partial, extra={"metrics": metrics})
    return {"out": str(run.finish()), **metrics}
