"""Fine-tune a state world model's success head on its own branches, labelled by the
simulator (``vlar train success-head``, issue 16).

The head is trained with the dynamics on recorded episodes, where it reads real states.
The search reads it on the states the model imagines, and there it is wrong where it
matters: a branch it says succeeds that the real one does not blocks the corrections the
search would take. :mod:`~vlar_torchrl.trainers.branch_replay` records the model's input
at every step of the search's branches (its own imagined state, the executed action) with
the simulator's success of the same actions; this fine-tunes only the separate success
MLPs (``--model.success-head separate``: the dynamics, and so the imagined states, stay
exactly as they were) with a binary cross-entropy on those steps, plus ``data_weight``
times the one on the model's own training episodes (so that the tasks whose branches
hold few successes keep what the episodes taught). Every member reads the same inputs
(the members' mean state, as in the search) on its own bootstrap batch.

A share ``val_fraction`` of the roots (all the branches of a root together) is held out:
the metrics before and after, on their steps and on their branches (success said at some
step against the real branch's), are saved with the model. The tuned model is a new
folder (``out``); the model it starts from is left as it is.

Example:
    >>> from vlar_torchrl.trainers.success_head import TrainSuccessHeadConfig
    >>> TrainSuccessHeadConfig(branches=()).validate()
    Traceback (most recent call last):
    ...
    ValueError: branches is empty: pass the folders of `vlar collect-branches` (--branches)
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from vlar_torchrl.data import read_columns
from vlar_torchrl.world_models import StateEnsembleWorldModel
from vlar_torchrl.world_models.state_history import episode_history

from .branch_replay import load_branches
from .run_dir import RunDir, TrainingOptions
from .value import auroc

__all__ = ["TrainSuccessHeadConfig", "head_metrics", "train_success_head"]

RUN_CONFIG = "train_success_head_config.json"
WORLD_MODEL_CONFIG = "train_world_model_config.json"


@dataclass
class TrainSuccessHeadConfig(TrainingOptions):
    """The fine-tuning of a world model's success head (``vlar train success-head``).

    Attributes:
        world_model: the folder of the trained state world model (separate success head).
        branches: folders of ``vlar collect-branches`` recorded with that model.
        data: the episodes mixed in (LeRobot datasets); empty: the model's own training
            data, as its ``train_world_model_config.json`` names it.
        data_weight: weight of the episodes' loss against the branches' (0: branches only).
        out: the tuned model's folder (must not exist, unless resuming).
        val_fraction: share of the branches' roots held out.
    """

    world_model: Path = Path("runs/world-model")
    branches: tuple[Path, ...] = (Path("data/branches"),)
    data: tuple[Path, ...] = ()
    data_weight: float = 1.0
    out: Path = Path("runs/world-model-tuned")
    steps: int = 1500
    lr: float = 3e-4

    def validate(self) -> None:
        self.validate_training()
        if not self.branches:
            raise ValueError(
                "branches is empty: pass the folders of `vlar collect-branches` (--branches)"
            )
        if not self.data_weight >= 0:
            raise ValueError(f"data_weight must be >= 0, got {self.data_weight}")

    def episodes(self) -> list[str]:
        """The episode folders mixed in: ``data``, or the model's own training data."""
        if self.data:
            return [str(d) for d in self.data]
        saved = Path(self.world_model) / WORLD_MODEL_CONFIG
        if not saved.exists():
            raise FileNotFoundError(
                f"{self.world_model} has no {WORLD_MODEL_CONFIG} naming its training data: "
                "pass the episodes to mix in with --data (or --data-weight 0)"
            )
        data = json.loads(saved.read_text())["data"]
        return [data] if isinstance(data, str) else list(data)


def head_metrics(p: torch.Tensor, label: torch.Tensor, threshold: float) -> dict:
    """Step metrics of success probabilities ``p`` ``[G, T]`` against ``label`` ``[G, T]``
    (BCE, AUROC, precision and recall at ``threshold``), and branch metrics: a branch is
    said to succeed where some step's ``p`` reaches the threshold, and succeeds where its
    last label is set."""
    y = label.float().reshape(-1)
    q = p.reshape(-1).clamp(1e-6, 1 - 1e-6)
    said, real = p >= threshold, label.bool()
    branch_said, branch_real = said.any(1), real[:, -1]

    def share(a, b):
        return float(a.sum() / b.sum()) if bool(b.any()) else float("nan")

    return {
        "bce": float(torch.nn.functional.binary_cross_entropy(q, y)),
        "auroc": auroc(q, y.bool()) if 0 < float(y.mean()) < 1 else float("nan"),
        "precision": share(said & real, said),
        "recall": share(said & real, real),
        "branch_precision": share(branch_said & branch_real, branch_said),
        "branch_recall": share(branch_said & branch_real, branch_real),
        "branches": int(p.shape[0]),
        "branches_said": int(branch_said.sum()),
        "branches_real": int(branch_real.sum()),
    }


def _branch_inputs(ens, folders) -> tuple:
    """Raw head inputs ``[G, T, in]``, labels ``[G, T]``, each branch's root group ``[G]``
    (distinct across folders and tasks) and task name, of every folder."""
    xs, ys, groups, names = [], [], [], []
    offset = 0
    for folder in folders:
        data, info = load_branches(folder)
        g, t, s = data["states"].shape
        if s != ens.config.state_dim or data["actions"].shape[-1] != ens.config.action_dim:
            raise ValueError(
                f"{folder} holds states of {s} and actions of {data['actions'].shape[-1]} "
                f"values; the model reads {ens.config.state_dim} and {ens.config.action_dim}: "
                "collect the branches with this world model"
            )
        task = data["model_task"]
        if ens.config.tasks is not None and bool((task < 0).any()):
            raise ValueError(f"{folder} was recorded with a task-blind model; this one is not")
        flat_task = None if ens.config.tasks is None else task.repeat_interleave(t)
        history = data.get("histories")
        if (history is None) != (not ens.config.history) or (
            history is not None and history.shape[-1] != ens.config.history_dim
        ):
            width = 0 if history is None else history.shape[-1]
            raise ValueError(
                f"{folder} holds a history of {width} values per step; the model reads "
                f"{ens.config.history_dim}: collect the branches with this world model"
            )
        if history is not None:
            history = history.reshape(g * t, -1)
        x = ens.inputs(
            data["states"].reshape(g * t, s),
            data["actions"].reshape(g * t, -1),
            flat_task,
            history,
        )
        xs.append(x.reshape(g, t, -1))
        ys.append(data["labels"].float())
        key = data["task"] * (int(data["root"].max()) + 1) + data["root"]
        groups.append(key + offset)
        offset += int(key.max()) + 1
        names += [info["tasks"][i] for i in data["task"].tolist()]
    return torch.cat(xs), torch.cat(ys), torch.cat(groups), names


def train_success_head(cfg: TrainSuccessHeadConfig, *, progress: bool = True) -> dict:
    """Fine-tune (or resume) the head; returns the held-out metrics before and after."""
    cfg.validate()
    episodes = cfg.episodes() if cfg.data_weight > 0 else []
    t0 = time.perf_counter()
    model = StateEnsembleWorldModel.from_pretrained(cfg.world_model)
    ens = model.ensemble
    if not ens.separate:
        raise ValueError(
            f"{cfg.world_model} has a shared success head (one output of the dynamics MLP): "
            "tuning it would change the imagined states too; train the model with "
            "--model.success-head separate"
        )
    if ens.config.chunk_size is not None:
        raise ValueError("the branches are single steps; this model steps chunks")
    x, y, group, names = _branch_inputs(ens, cfg.branches)
    # bad input is refused above, before the run's folder exists
    data = [*episodes, *map(str, cfg.branches)]
    run = RunDir.for_config(cfg, RUN_CONFIG, data=data)
    g = torch.Generator().manual_seed(cfg.seed)
    roots = torch.unique(group)
    held = roots[
        torch.randperm(roots.numel(), generator=g)[
            : max(1, round(cfg.val_fraction * roots.numel()))
        ]
    ]
    val = torch.isin(group, held)
    if bool(val.all()):
        raise ValueError(f"{roots.numel()} roots leave none for training; collect more branches")
    train_x, train_y = x[~val].reshape(-1, x.shape[-1]), y[~val].reshape(-1)

    data_x = data_y = None
    if episodes:
        cols = read_columns(episodes, ["observation.state", "action", "next.success"])
        task = None
        if ens.config.tasks is not None:  # the datasets' task names as the model's indices
            task = ens.task_index(list(cols["tasks"]))[cols["task_index"].long().reshape(-1)]
        history = None
        if ens.config.history:  # rebuilt from the episodes, as the model was trained
            history, _ = episode_history(
                cols["observation.state"],
                cols["action"],
                cols["episode_index"],
                cols["frame_index"],
                ens.config.history,
            )
        data_x = ens.inputs(cols["observation.state"], cols["action"], task, history)
        data_y = (cols["next.success"].reshape(-1) > 0.5).float()

    def probabilities(rows) -> torch.Tensor:
        with torch.no_grad():
            _, logit = ens.member_outputs(x[rows].reshape(-1, x.shape[-1]))
        return ens.success_probability(logit).reshape(-1, x.shape[1])

    threshold = ens.config.success_threshold
    before = head_metrics(probabilities(val), y[val], threshold)
    head = [p for name, p in ens.named_parameters() if name.startswith("success_")]
    optim = torch.optim.Adam(head, lr=cfg.lr)
    e, b = ens.config.members, cfg.batch_size
    bce = torch.nn.functional.binary_cross_entropy_with_logits

    def loss_fn():
        idx = torch.randint(train_y.numel(), (e, b), generator=g)
        _, logit = ens.member_outputs(train_x[idx])
        loss = bce(logit, train_y[idx])
        if data_x is not None:
            jdx = torch.randint(data_y.numel(), (e, b), generator=g)
            _, logit = ens.member_outputs(data_x[jdx])
            loss = loss + cfg.data_weight * bce(logit, data_y[jdx])
        return loss

    run.fit(
        ens,
        optim,
        g,
        loss_fn,
        steps=cfg.steps,
        checkpoint_every=cfg.checkpoint_every,
        desc="tune success head",
        progress=progress,
        lr_schedule=cfg.lr_schedule,
    )
    p = probabilities(val)
    held_names = [n for n, v in zip(names, val.tolist()) if v]
    by_task = {}
    for name in sorted(set(held_names)):
        rows = torch.tensor([n == name for n in held_names])
        by_task[name] = head_metrics(p[rows], y[val][rows], threshold)
    metrics = {
        "val_before": before,
        "val_after": head_metrics(p, y[val], threshold),
        "val_after_by_task": by_task,
        "train_branch_steps": int(train_y.numel()),
        "train_branch_successes": int(train_y.sum()),
        "val_roots": int(held.numel()),
        "tuned_from": str(cfg.world_model),
        "seconds": time.perf_counter() - t0,
    }
    model.save_pretrained(run.partial, extra={"metrics": metrics})
    return {"out": str(run.finish()), **metrics}
