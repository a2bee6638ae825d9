"""Train the image world model (encoder, latent dynamics, decoder) on LeRobot episodes.

Each sample is a window of one episode: the frame ``o_t``, the next ``horizon`` steps'
actions (one action or a chunk of H per step) and their frames ``o_{t+H}, ...``. The
first frame is encoded, the latent is rolled forward through the dynamics with the
window's actions (open loop), and every latent is decoded over ``o_t``; the loss sums

* the image error of every decoded frame (reconstruction of ``o_t`` and prediction of
  the later ones; squared error summed over pixels, in [0, 1]),
* ``consistency_weight`` times the distance of each predicted latent to the encoding of
  the true frame (not back-propagated into that encoding),
* ``success_weight`` times the success BCE of every predicted step (any success among
  the H frames the step runs through),
* ``state_weight`` times the squared error of the open-loop state (rolled from the true
  first state, each error divided by the std of one step's change), when the model
  predicts it,
* ``progress_weight`` times the squared error of the progress head (eq. 7's target, in
  [0, 1]) on every latent of the window, encoded and predicted, when the model has one
  (``model.progress_head``): the paper's reward head on the world model's latent. The
  labels are the value's keyframe labels (:func:`~vlar_torchrl.values.progress_labels`
  on the frames, ``progress_min_change``) interpolated between keyframes; only episodes
  that succeed carry them (a failed rollout's last frame is no progress 1),
* ``scene_weight`` times the image error of the scene decoder (the frame painted from
  the latent alone) on every latent of the window, when the model has one
  (``model.scene_decoder``), so that the latent describes the scene.

Episodes are split into train and held-out sets (seeded); the held-out 1-step and
open-loop 5-step image MSE are reported next to copying the last frame, and
``strip.png`` shows real frames over the model's open-loop predictions of a held-out
episode (the rollouts and these metrics: :mod:`vlar_torchrl.trainers.image_world_model_eval`).
Several dataset folders (the demonstrations and the base policy's failed rollouts) are
read as one. Runs write into ``<out>.partial``, checkpoint, and resume (see
:mod:`vlar_torchrl.trainers.run_dir`).

Examples:
    >>> from vlar_torchrl.trainers.image_world_model import TrainImageWorldModelConfig
    >>> TrainImageWorldModelConfig().model.image_size
    64
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch.nn import functional as F
from tqdm.auto import tqdm

from vlar_torchrl.data import read_images
from vlar_torchrl.values import dense_progress_labels
from vlar_torchrl.world_models import ImageWorldModel, ImageWorldModelConfig

from .image_world_model_eval import (
    decode,
    held_out_errors,
    image_rollout_errors,
    open_loop,
    progress_metrics,
    rollout,
    save_strip,
    scene_metrics,
    strip,
    windows,
)
from .run_dir import RunDir, TrainingOptions, held_out_episodes, set_lr

__all__ = [
    "TrainImageWorldModelConfig",
    "image_rollout_errors",
    "open_loop",
    "save_strip",
    "train_image_world_model",
]

RUN_CONFIG = "train_image_world_model_config.json"
STRIP_NAME = "strip.png"


@dataclass
class TrainImageWorldModelConfig(TrainingOptions):
    """An image world-model training run (plus :class:`TrainingOptions`).

    Attributes:
        data: one or more LeRobot dataset folders (``observation.image``,
            ``observation.state``, ``action``, ``next.success``), read as one.
        out: the folder of the trained model (must not exist, unless resuming).
        model: the architecture (its ``chunk_size`` is the H of a step).
        steps: optimiser steps.
        batch_size: windows per step.
        lr: Adam's learning rate.
        horizon: model steps of the open-loop latent rollout in the loss.
        consistency_weight: weight of the predicted-latent to encoded-latent distance.
        success_weight: weight of the success BCE.
        state_weight: weight of the state error (with ``model.predict_state``).
        progress_weight: weight of the progress error (with ``model.progress_head``).
        progress_min_change: visible change between the progress labels' keyframes
            (mean absolute pixel change in [0, 1], as the image value's).
        scene_weight: weight of the scene decoder's image error (with
            ``model.scene_decoder``).
        grad_clip: gradient norm clipping.
        eval_starts: held-out windows scored (evenly spaced over all of them).
        strip_steps: open-loop steps shown in ``strip.png``.
        device: where the model trains (``"cpu"``, ``"cuda"``).
    """

    data: tuple[Path, ...] = (Path("data/mw-dev"),)
    out: Path = Path("runs/image-world-model")
    model: ImageWorldModelConfig = field(default_factory=ImageWorldModelConfig)
    steps: int = 3000
    batch_size: int = 16
    lr: float = 6e-4
    horizon: int = 3
    consistency_weight: float = 1.0
    success_weight: float = 1.0
    state_weight: float = 1.0
    progress_weight: float = 1.0
    progress_min_change: float = 0.01
    scene_weight: float = 1.0
    grad_clip: float = 100.0
    eval_starts: int = 1024
    strip_steps: int = 8
    device: str = "cpu"

    def validate(self) -> None:
        self.model.validate()
        self.validate_training()
        if not self.data:
            raise ValueError("data must name at least one dataset folder (--data DIR [DIR ...])")
        for name in ("horizon", "eval_starts", "strip_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "consistency_weight",
            "success_weight",
            "state_weight",
            "progress_weight",
            "progress_min_change",
            "scene_weight",
            "grad_clip",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    def to_json(self) -> dict:
        data = super().to_json()
        data["data"] = [str(p) for p in self.data]
        return data


def train_image_world_model(cfg: TrainImageWorldModelConfig, *, progress: bool = True) -> dict:
    """Train (or resume) the image world model; returns held-out errors, times and the
    folder."""
    cfg.validate()
    run = RunDir.for_config(cfg, RUN_CONFIG, data=cfg.data)
    t0 = time.perf_counter()
    cols = read_images(
        cfg.data, "observation.image", extra=["observation.state", "action", "next.success"]
    )
    images, state, action = cols["observation.image"], cols["observation.state"], cols["action"]
    success, episode = cols["next.success"].reshape(-1) > 0.5, cols["episode_index"]
    mc = cfg.model
    if tuple(images.shape[1:]) != (3, mc.image_size, mc.image_size):
        raise ValueError(
            f"the dataset's frames are {tuple(images.shape[1:])}; the model expects "
            f"(3, {mc.image_size}, {mc.image_size}) (--model.image-size)"
        )
    if action.shape[1] != mc.action_dim or (mc.predict_state and state.shape[1] != mc.state_dim):
        raise ValueError(
            f"the dataset has states of {state.shape[1]} and actions of {action.shape[1]} "
            f"values; the model expects {mc.state_dim} and {mc.action_dim} (--model.state-dim, "
            "--model.action-dim)"
        )
    for name, values in (("observation.state", state), ("action", action)):
        if not torch.isfinite(values).all():
            raise ValueError(f"the dataset's {name!r} holds NaN or infinite values; fix the data")
    h, k = mc.chunk_size or 1, cfg.horizon
    held = held_out_episodes(episode, cfg.val_fraction, torch.Generator().manual_seed(cfg.seed))
    train_rows = ~torch.isin(episode, held)
    t_all = windows(episode, k * h)
    t_train = t_all[train_rows[t_all]]
    if t_train.numel() == 0:
        raise ValueError(
            f"no training episode is longer than horizon x chunk = {k * h} frames; lower "
            "--horizon or --model.chunk-size"
        )
    frame_steps = h * torch.arange(k + 1)  # frame offsets of the window's model steps
    # success of model step i: any success among the H frames it runs through
    hit_rows = torch.arange(k * h).reshape(k, h)
    progress_label = labelled = None
    if mc.progress_head:
        progress_label = dense_progress_labels(images, episode, cfg.progress_min_change)
        won = torch.zeros(int(episode.max()) + 1, dtype=torch.bool)
        won[episode[success]] = True
        labelled = won[episode]  # rows of episodes that succeed
        if not bool(labelled[train_rows].any()):
            raise ValueError(
                "the progress head learns from successful episodes, and no training "
                "episode succeeds; add demonstrations (or train without --model.progress-head)"
            )

    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    model = ImageWorldModel(mc, device=device)
    nets = model.networks
    if mc.predict_state:
        nets.state_mean.copy_(state[train_rows].mean(0).to(device))
        nets.state_std.copy_(state[train_rows].std(0).clamp_min(1e-6).to(device))
        t_one = windows(episode, h)
        t_one = t_one[train_rows[t_one]]
        delta = state[t_one + h] - state[t_one]
        nets.delta_mean.copy_(delta.mean(0).to(device))
        nets.delta_std.copy_(delta.std(0).clamp_min(1e-6).to(device))
    optim = torch.optim.Adam(nets.parameters(), lr=cfg.lr)
    g = torch.Generator().manual_seed(cfg.seed + 1)
    step = run.resume(nets, optim, g)
    bar = tqdm(total=cfg.steps, initial=step, desc="train image world model", disable=not progress)
    nets.train()
    losses = []
    while step < cfg.steps:
        set_lr(optim, cfg.lr_schedule, step, cfg.steps)
        t = t_train[torch.randint(0, t_train.shape[0], (cfg.batch_size,), generator=g)]
        frames = images[t.unsqueeze(1) + frame_steps].to(device)  # [B, K + 1, 3, S, S]
        target = frames.float() / 255.0
        context = frames[:, 0]
        true_state = state[t.unsqueeze(1) + frame_steps].to(device)  # [B, K + 1, S]
        first_state = true_state[:, 0] if mc.predict_state else None
        zs, states = rollout(nets, context, first_state, action, t, k)  # [B, K + 1, ...]
        pred = decode(nets, zs, context, states)
        image_loss = ((pred - target.reshape(pred.shape)) ** 2).sum((1, 2, 3)).mean()
        if mc.scene_decoder:
            scene = nets.decode_scene(zs.flatten(0, 1))
            scene_loss = ((scene - target.reshape(scene.shape)) ** 2).sum((1, 2, 3)).mean()
            image_loss = image_loss + cfg.scene_weight * scene_loss
        with torch.no_grad():
            encoded = nets.encode(frames[:, 1:].reshape(-1, *frames.shape[2:]))
        consistency = ((zs[:, 1:].reshape(encoded.shape) - encoded) ** 2).sum(-1).mean()
        hit = success[t.unsqueeze(1).unsqueeze(2) + hit_rows].any(-1).float().to(device)
        logit = nets.success_logit(zs[:, 1:].reshape(-1, mc.latent_dim)).reshape(hit.shape)
        loss = (
            image_loss
            + cfg.consistency_weight * consistency
            + cfg.success_weight * F.binary_cross_entropy_with_logits(logit, hit)
        )
        if mc.predict_state:
            error = (states[:, 1:] - true_state[:, 1:]) / nets.delta_std
            loss = loss + cfg.state_weight * (error**2).mean()
        if mc.progress_head:
            rows = t.unsqueeze(1) + frame_steps  # [B, K + 1]
            mask = labelled[rows].to(device).float()
            pred_progress = torch.sigmoid(nets.progress_logit(zs.flatten(0, 1))).reshape(rows.shape)
            error = (pred_progress - progress_label[rows].to(device)) ** 2  # eq. 7, on the latent
            loss = loss + cfg.progress_weight * (error * mask).sum() / mask.sum().clamp_min(1.0)
        optim.zero_grad()
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(nets.parameters(), cfg.grad_clip)
        optim.step()
        step += 1
        losses.append(loss.detach())
        bar.update(1)
        if step % 50 == 0:
            bar.set_postfix(
                loss=f"{loss.item():.2f}", image=f"{image_loss.item():.2f}", refresh=False
            )
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            run.save_checkpoint(nets, optim, g, step)
    bar.close()
    train_seconds = time.perf_counter() - t0
    nets.eval()
    val = torch.isin(episode, held)

    def held_out(rows: torch.Tensor) -> dict:
        return held_out_errors(
            nets, images[rows], action[rows], episode[rows], state[rows], cfg.eval_starts
        )

    metrics = held_out(val)
    if mc.progress_head:
        metrics.update(
            progress_metrics(nets, images, action, episode, val & labelled, cfg.progress_min_change)
        )
    if mc.scene_decoder:
        metrics.update(scene_metrics(nets, images[val], cfg.eval_starts))
    if len(cfg.data) > 1:  # each dataset's held-out episodes alone (demos vs failures)
        source = cols["dataset_index"]
        metrics["val_by_data"] = {
            str(root): held_out(val & (source == i))
            for i, root in enumerate(cfg.data)
            if bool((val & (source == i)).any())
        }
    metrics.update(
        val_episodes=int(held.numel()),
        train_windows=int(t_train.shape[0]),
        train_frames=int(train_rows.sum()),
        first_loss=float(torch.stack(losses[:50]).mean()) if losses else None,
        final_loss=float(torch.stack(losses[-50:]).mean()) if losses else None,
        train_seconds=train_seconds,
    )
    strip_path = run.partial / STRIP_NAME
    metrics.update(strip(nets, images, state, action, episode, held, cfg.strip_steps, strip_path))
    metrics["seconds"] = time.perf_counter() - t0
    model.save_pretrained(run.partial, extra={"metrics": metrics})
    return {"out": str(run.finish()), **metrics}
