"""Train the state world model (an MLP ensemble) on LeRobot demonstrations, and score it.

Transitions ``(s_t, a_t .. a_{t+H-1}) -> (s_{t+H}, success_{t+H})`` are cut inside each
episode (with ``per_task``, each with its episode's task, one-hot in the input). The
success head also learns from an episode's last step, whose next state the dataset does
not hold but whose ``next.success`` it does: a rollout that ends at its first success
(``steps_after_success`` 0) has its only success there. Episodes are split into train
and held-out sets (seeded). Each member sees its own bootstrap of the training batch.
Held-out 1-step and 5-step (open loop, the model fed its own predictions) state errors
are reported next to the copy-the-last-state baseline. Runs write into ``<out>.partial``,
checkpoint, and resume (see :mod:`vlar_torchrl.trainers.run_dir`).

Examples:
    >>> from vlar_torchrl.trainers.world_model import TrainWorldModelConfig
    >>> TrainWorldModelConfig().model.members
    5
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from vlar_torchrl.data import dataset_episodes, read_columns
from vlar_torchrl.world_models import StateEnsembleConfig, StateEnsembleWorldModel

from .run_dir import RunDir, TrainingOptions, held_out_episodes

__all__ = ["TrainWorldModelConfig", "rollout_errors", "train_world_model"]

RUN_CONFIG = "train_world_model_config.json"


@dataclass
class TrainWorldModelConfig(TrainingOptions):
    """A state world-model training run (plus :class:`TrainingOptions`; ``batch_size`` is
    per member).

    Attributes:
        data: one or more LeRobot dataset folders (``observation.state``, ``action``,
            ``next.success``): the demonstrations, and the base policy's failed rollouts
            (``vlar collect --policy P --keep failures``).
        out: the folder of the trained model (must not exist, unless resuming).
        model: the ensemble's architecture (its ``chunk_size`` is the H of a step).
        steps: optimiser steps.
        per_task: condition the model on the task: ``model.tasks`` becomes the datasets'
            instructions (or, when given, must hold all of them): it broke fewer layouts
            in the search around BC (10 -> 6 of 80). ``False``: a task-blind model.
    """

    data: tuple[Path, ...] = (Path("data/mw-dev"),)
    out: Path = Path("runs/world-model")
    model: StateEnsembleConfig = field(default_factory=StateEnsembleConfig)
    steps: int = 5000
    per_task: bool = True

    def validate(self) -> None:
        self.model.validate()
        self.validate_training()


def _transitions(state, action, episode, horizon: int):
    """Indices t with t + horizon in the same episode, and the H actions from t."""
    n = state.shape[0]
    t = torch.arange(max(0, n - horizon))
    t = t[episode[t] == episode[t + horizon]]
    actions = torch.stack([action[t + i] for i in range(horizon)], 1)
    return t, actions


def _labelled_steps(episode, horizon: int):
    """Indices t whose H actions ``t .. t+H-1`` lie in one episode (the success of the
    step is known), and whether ``s_{t+H}`` does too (the state delta is known)."""
    n = episode.shape[0]
    t = torch.arange(max(0, n - horizon + 1))
    t = t[episode[t] == episode[t + horizon - 1]]
    nxt = t + horizon
    has_next = (nxt < n) & (episode[nxt.clamp(max=n - 1)] == episode[t])
    return t, has_next


def rollout_errors(
    model: StateEnsembleWorldModel, state, action, episode, steps: int, task=None
) -> tuple[float, float]:
    """Mean squared error of the model's ``steps``-step open-loop prediction, and of
    copying the last state, over every start with ``steps`` actions left in its episode
    (``task``: each row's task index, for a task-conditioned model)."""
    h = model.config.chunk_size or 1
    t, _ = _transitions(state, action, episode, steps * h)
    s = state[t]
    with torch.no_grad():
        for i in range(steps):
            a = torch.stack([action[t + i * h + j] for j in range(h)], 1)
            nxt, _, _ = model.ensemble(s, a, None if task is None else task[t])
            s = nxt
    target = state[t + steps * h]
    return float(((s - target) ** 2).mean()), float(((state[t] - target) ** 2).mean())


def _with_tasks(mc: StateEnsembleConfig, cols: dict):
    """The model config conditioned on the data's tasks, and each row's index in them."""
    names = list(cols["tasks"])
    tasks = tuple(mc.tasks) if mc.tasks is not None else tuple(names)
    missing = [name for name in names if name not in tasks]
    if missing:
        raise ValueError(
            f"the data has tasks {missing} that --model.tasks does not list {list(tasks)}: "
            "leave --model.tasks unset (the data's tasks are used) or add them"
        )
    index = torch.tensor([tasks.index(name) for name in names], dtype=torch.long)
    return replace(mc, tasks=tasks), index[cols["task_index"].long().reshape(-1)]


def _read(cfg: TrainWorldModelConfig):
    """The data's columns, and the model config (with its tasks) and each row's task index
    (``None``: a task-blind model), checked against the data's shapes."""
    cols = read_columns(cfg.data, ["observation.state", "action", "next.success"])
    state, action = cols["observation.state"], cols["action"]
    mc, task = cfg.model, None
    if cfg.per_task:
        mc, task = _with_tasks(mc, cols)
    if state.shape[1] != mc.state_dim or action.shape[1] != mc.action_dim:
        raise ValueError(
            f"the dataset has states of {state.shape[1]} and actions of {action.shape[1]} "
            f"values; the model expects {mc.state_dim} and {mc.action_dim} (--model.state-dim, "
            "--model.action-dim)"
        )
    return cols, mc, task


def _training_steps(cols: dict, train_rows, h: int):
    """The training steps ``t``, whether each has a next state, their H actions, whether a
    success falls among their H frames, and their state deltas (0 where no next state)."""
    state, action = cols["observation.state"], cols["action"]
    success = cols["next.success"].reshape(-1) > 0.5
    t, has_next = _labelled_steps(cols["episode_index"], h)
    keep = train_rows[t]
    t_train, has_next = t[keep], has_next[keep]
    a_train = torch.stack([action[t_train + i] for i in range(h)], 1)
    hit = torch.stack([success[t_train + i] for i in range(h)], 1).any(1).float()
    nxt = torch.where(has_next, t_train + h, t_train)
    delta = state[nxt] - state[t_train]
    if not bool(has_next.any()):
        raise ValueError(
            f"no training episode has {h + 1} frames: nothing to learn the dynamics from "
            "(collect longer episodes, or lower --model.chunk-size)"
        )
    return t_train, has_next, a_train, hit, delta


def _one_step_loss(ens, inputs, delta, has_next, hit, g, batch_size: int):
    """The one-step loss of a bootstrap batch per member (``[E, batch]`` rows drawn with
    ``g``): the normalised state delta where the next state is known, plus the success
    BCE."""
    target = (delta - ens.delta_mean) / ens.delta_std
    weight = has_next.float()
    # an explicit pos_weight of 1 keeps BCE's weighted path: the models stay bit for bit
    pos_weight = torch.tensor(1.0)
    shape = (ens.config.members, batch_size)

    def loss_fn():
        idx = torch.randint(0, inputs.shape[0], shape, generator=g)
        delta_pred, logit = ens.member_outputs(inputs[idx])
        w = weight[idx]
        squared = ((delta_pred - target[idx]) ** 2).mean(-1)
        loss = (squared * w).sum() / w.sum().clamp_min(1.0)
        return loss + torch.nn.functional.binary_cross_entropy_with_logits(
            logit, hit[idx], pos_weight=pos_weight
        )

    return loss_fn


def _held_out_errors(model, cols: dict, task, held, roots: list) -> dict:
    """The 1- and 5-step errors on the held-out episodes (and copying's), and, with several
    datasets, on each one's held-out episodes alone (demos vs failures)."""
    state, action, episode = cols["observation.state"], cols["action"], cols["episode_index"]
    val = torch.isin(episode, held)

    def errors(rows: torch.Tensor) -> dict:
        sv, av, ev = state[rows], action[rows], episode[rows]
        tv = None if task is None else task[rows]
        m1, c1 = rollout_errors(model, sv, av, ev, 1, tv)
        m5, c5 = rollout_errors(model, sv, av, ev, 5, tv)
        return {
            "val_mse_1": m1,
            "val_mse_1_copy_last": c1,
            "val_mse_5": m5,
            "val_mse_5_copy_last": c5,
        }

    out = {"all": errors(val)}
    if len(roots) > 1:
        source = cols["dataset_index"]
        out["by_data"] = {
            str(root): errors(val & (source == i))
            for i, root in enumerate(roots)
            if bool((val & (source == i)).any())
        }
    return out


def train_world_model(cfg: TrainWorldModelConfig, *, progress: bool = True) -> dict:
    """Train (or resume) the world model; returns held-out errors, times and the folder."""
    cfg.validate()
    run = RunDir.for_config(cfg, RUN_CONFIG, data=cfg.data)
    t0 = time.perf_counter()
    cols, mc, task = _read(cfg)
    state, episode = cols["observation.state"], cols["episode_index"]
    h = mc.chunk_size or 1
    held = held_out_episodes(episode, cfg.val_fraction, torch.Generator().manual_seed(cfg.seed))
    train_rows = ~torch.isin(episode, held)
    t_train, has_next, a_train, hit, delta = _training_steps(cols, train_rows, h)

    torch.manual_seed(cfg.seed)
    model = StateEnsembleWorldModel(mc)
    ens = model.ensemble
    inputs = ens.inputs(state[t_train], a_train, None if task is None else task[t_train])
    ens.input_mean.copy_(inputs.mean(0))
    ens.input_std.copy_(inputs.std(0).clamp_min(1e-6))
    ens.delta_mean.copy_(delta[has_next].mean(0))
    ens.delta_std.copy_(delta[has_next].std(0).clamp_min(1e-6))
    optim = torch.optim.Adam(ens.parameters(), lr=cfg.lr)
    g = torch.Generator().manual_seed(cfg.seed + 1)
    loss_fn = _one_step_loss(ens, inputs, delta, has_next, hit, g, cfg.batch_size)
    run.fit(ens, optim, g, loss_fn, cfg, desc="train world model", progress=progress)

    roots = [cfg.data] if isinstance(cfg.data, (str, Path)) else list(cfg.data)
    errors = _held_out_errors(model, cols, task, held, roots)
    metrics = {
        **errors["all"],
        "train_transitions": int(has_next.sum()),
        "train_success_labels": int(t_train.shape[0]),
        "train_successes": int(hit.sum()),
        "val_episodes": int(held.numel()),
        "seconds": time.perf_counter() - t0,
    }
    # what each dataset held: a later run tells a dataset grown since from this one
    metrics["episodes_by_data"] = {str(root): dataset_episodes(root) for root in roots}
    if "by_data" in errors:
        metrics["val_by_data"] = errors["by_data"]
    model.save_pretrained(run.partial, extra={"metrics": metrics})
    return {"out": str(run.finish()), **metrics}
