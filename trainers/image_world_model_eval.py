"""Open-loop rollouts of the image world model, and its trainer's held-out evaluation.

:func:`open_loop` rolls a model forward from true frames with recorded actions (the
rollout the trainer's loss runs too), :func:`image_rollout_errors` scores it against the
frames that followed and against copying the first frame, :func:`held_out_errors` turns
that into the trainer's ``val_*`` metrics, and :func:`save_strip` draws real frames over
predicted ones; the progress head's and the scene decoder's metrics come from
:func:`progress_metrics` and :func:`scene_metrics`.

Examples:
    >>> import tempfile, torch
    >>> from pathlib import Path
    >>> from vlar_torchrl.trainers.image_world_model_eval import save_strip
    >>> frames = torch.zeros(4, 3, 8, 8, dtype=torch.uint8)
    >>> save_strip([frames, frames], Path(tempfile.mkdtemp()) / "strip.png")  # 2 rows of 4
    (70, 34)
"""

from __future__ import annotations

from pathlib import Path

import torch

from vlar_torchrl.values import dense_progress_labels, progress_labels
from vlar_torchrl.world_models import ImageLatentModel

from .value import spearman

__all__ = [
    "decode",
    "held_out_errors",
    "image_rollout_errors",
    "open_loop",
    "progress_metrics",
    "rollout",
    "save_strip",
    "scene_metrics",
    "step_actions",
    "strip",
    "windows",
]


def windows(episode: torch.Tensor, span: int) -> torch.Tensor:
    """Start rows t with row t + span in the same episode."""
    n = episode.shape[0]
    t = torch.arange(max(0, n - span))
    return t[episode[t] == episode[t + span]]


def step_actions(action: torch.Tensor, t: torch.Tensor, step: int, h: int) -> torch.Tensor:
    """Flat actions ``[len(t), H * A]`` of model step ``step`` of windows starting at t."""
    rows = t.unsqueeze(1) + step * h + torch.arange(h)
    return action[rows].reshape(t.shape[0], -1)


def rollout(nets: ImageLatentModel, context, state, action, t, steps: int):
    """Latents ``[B, steps + 1, Z]`` and states ``[B, steps + 1, S]`` (or ``None``) of
    the open-loop rollout from frames ``context`` and states ``state`` at rows ``t``."""
    device = context.device
    h = nets.config.chunk_size or 1
    z = nets.encode(context)
    latents, states = [z], None
    if state is not None and nets.config.predict_state:
        states = [state]
    for i in range(steps):
        a = step_actions(action, t, i, h).to(device)
        z = nets.transition(z, a)
        latents.append(z)
        if states is not None:
            states.append(nets.next_state(z, states[-1], a))
    return torch.stack(latents, 1), None if states is None else torch.stack(states, 1)


def decode(nets: ImageLatentModel, zs, context, states) -> torch.Tensor:
    """Frames ``[B * (K + 1), 3, S, S]`` of latents ``[B, K + 1, Z]`` over the first
    frames ``[B, 3, S, S]``, from the rolled states' change (not back-propagated into the
    state head)."""
    change = None
    if nets.config.predict_state:
        change = (states - states[:, :1]).detach().flatten(0, 1)
    repeat = zs.shape[1]
    return nets.decode(zs.flatten(0, 1), context.repeat_interleave(repeat, 0), change)


@torch.no_grad()
def open_loop(
    nets: ImageLatentModel,
    images: torch.Tensor,
    action: torch.Tensor,
    t: torch.Tensor,
    steps: int,
    state: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The model's frames ``[len(t), steps + 1, 3, S, S]`` uint8 (and, when it predicts
    the state, states ``[len(t), steps + 1, S]``, else ``None``), starting from the true
    frames (and states ``state``, needed then) at rows ``t`` (index 0: the frame's
    reconstruction) and rolled ``steps`` model steps forward open loop with the actions
    ``action`` of the following rows."""
    device = next(nets.parameters()).device
    if nets.config.predict_state and state is None:
        raise ValueError("this model rolls the state forward: pass the states of the rows")
    context = images[t].to(device)
    first = state[t].to(device) if nets.config.predict_state else None
    zs, states = rollout(nets, context, first, action, t, steps)
    frames = decode(nets, zs, context, states)
    frames = ImageLatentModel.to_uint8(frames).reshape(t.numel(), steps + 1, *frames.shape[1:])
    return frames.cpu(), None if states is None else states.cpu()


def image_rollout_errors(
    nets: ImageLatentModel,
    images: torch.Tensor,
    action: torch.Tensor,
    episode: torch.Tensor,
    steps: int,
    max_starts: int,
    state: torch.Tensor | None = None,
    chunk: int = 256,
) -> dict:
    """Errors of the model's open-loop predictions after 1 .. ``steps`` model steps and
    of copying the first frame, over at most ``max_starts`` evenly spaced windows with
    ``steps`` steps left in their episode.

    Returns ``image`` and ``image_copy_last`` (per-step image MSE, pixels in [0, 1]);
    when the model predicts the state (``state`` is then needed), ``state`` and
    ``state_copy_last`` (per-step state MSE); ``action_effect``, the image MSE between
    the last predicted frames under the recorded actions and under their negatives (0
    for a model that ignores its actions), and ``windows`` (the number scored)."""
    h = nets.config.chunk_size or 1
    t = windows(episode, steps * h)
    if t.numel() == 0:
        raise ValueError(f"no held-out episode is longer than {steps * h} frames")
    if t.numel() > max_starts:
        t = t[torch.linspace(0, t.numel() - 1, max_starts).round().long()]
    with_state = nets.config.predict_state
    sums = {
        key: torch.zeros(steps, dtype=torch.float64)
        for key in ("image", "image_copy_last", "state", "state_copy_last")
    }
    effect = 0.0
    for part in t.split(chunk):
        frames, states = open_loop(nets, images, action, part, steps, state)
        pred = frames.float() / 255.0
        first = images[part].float() / 255.0
        for i in range(1, steps + 1):
            real = images[part + i * h].float() / 255.0
            sums["image"][i - 1] += ((pred[:, i] - real) ** 2).mean((1, 2, 3)).sum().double()
            sums["image_copy_last"][i - 1] += ((first - real) ** 2).mean((1, 2, 3)).sum().double()
            if with_state:
                true = state[part + i * h]
                sums["state"][i - 1] += ((states[:, i] - true) ** 2).mean(-1).sum().double()
                copy = (state[part] - true) ** 2
                sums["state_copy_last"][i - 1] += copy.mean(-1).sum().double()
        flipped, _ = open_loop(nets, images, -action, part, steps, state)
        last = flipped[:, -1].float() / 255.0
        effect += float(((pred[:, -1] - last) ** 2).mean((1, 2, 3)).sum())
    n = t.numel()
    out = {key: (value / n).tolist() for key, value in sums.items()}
    if not with_state:
        del out["state"], out["state_copy_last"]
    return {**out, "action_effect": effect / n, "windows": n}


def save_strip(rows: list[torch.Tensor], path: str | Path, scale: int = 2, gap: int = 2):
    """Write rows of frames (each ``[T, 3, S, S]`` uint8) as one PNG grid, each frame
    scaled ``scale`` times, ``gap`` white pixels between frames; returns its (width,
    height)."""
    from PIL import Image

    count, side = rows[0].shape[0], rows[0].shape[-1] * scale
    width, height = count * side + (count - 1) * gap, len(rows) * side + (len(rows) - 1) * gap
    canvas = Image.new("RGB", (width, height), (255, 255, 255))
    for r, frames in enumerate(rows):
        for c, frame in enumerate(frames):
            tile = Image.fromarray(frame.permute(1, 2, 0).contiguous().numpy())
            tile = tile.resize((side, side), Image.NEAREST)
            canvas.paste(tile, (c * (side + gap), r * (side + gap)))
    canvas.save(str(path))
    return width, height


def strip(nets, images, state, action, episode, held, steps: int, path: Path) -> dict:
    """Real frames, the model's open-loop frames and 4x their absolute error, for a
    held-out episode long enough, from a third into it."""
    h = nets.config.chunk_size or 1
    span = steps * h
    for e in held.tolist():
        rows = (episode == e).nonzero().reshape(-1)
        if rows.numel() > span:
            break
    else:
        return {}
    start = int(rows[0]) + min(rows.numel() // 3, rows.numel() - 1 - span)
    t = torch.tensor([start])
    pred = open_loop(nets, images, action, t, steps, state)[0][0]
    real = images[start + h * torch.arange(steps + 1)]
    error = ((pred.float() - real.float()).abs() * 4).clamp(0, 255).to(torch.uint8)
    size = save_strip([real, pred, error], path)
    return {"strip_episode": int(e), "strip_start_frame": start - int(rows[0]), "strip_size": size}


@torch.no_grad()
def scene_metrics(nets, images: torch.Tensor, count: int) -> dict:
    """Mean squared pixel error (in [0, 1]) of the scene decoder on held-out frames
    (``count`` evenly spaced) painted from their own latent (``val_scene_mse``), from
    another of these frames' latent (``val_scene_mse_shuffled``: the gap is what the latent
    says about its own frame), and of their mean frame (``val_scene_mse_mean_frame``)."""
    device = next(nets.parameters()).device
    rows = torch.linspace(0, images.shape[0] - 1, min(count, images.shape[0])).long()
    real = images[rows].float() / 255.0
    latent = torch.cat([nets.encode(images[i].to(device)) for i in rows.split(256)])
    shuffled = latent[torch.randperm(latent.shape[0], generator=torch.Generator().manual_seed(0))]

    def error(z: torch.Tensor) -> float:
        painted = torch.cat([nets.decode_scene(part).clamp(0, 1).cpu() for part in z.split(256)])
        return float(((painted - real) ** 2).mean())

    return {
        "val_scene_mse": error(latent),
        "val_scene_mse_shuffled": error(shuffled),
        "val_scene_mse_mean_frame": float(((real.mean(0) - real) ** 2).mean()),
    }


@torch.no_grad()
def progress_metrics(nets, images, action, episode, rows, min_change: float) -> dict:
    """Spearman correlation of the progress head with the progress labels on held-out
    successful episodes: at the keyframes, from their encoded frames
    (``val_progress_spearman``), and 5 model steps after them from the open-loop latent
    (``val_progress_spearman_5``, what the search scores)."""
    h = nets.config.chunk_size or 1
    device = next(nets.parameters()).device
    rows = rows.nonzero().reshape(-1)
    if rows.numel() == 0:
        return {}
    index, label = progress_labels(images[rows], episode[rows], min_change)
    index = rows[index]
    pred = torch.cat(
        [
            torch.sigmoid(nets.progress_logit(nets.encode(images[i].to(device))))
            for i in index.split(512)
        ]
    ).cpu()
    out = {"val_progress_spearman": spearman(pred, label), "val_progress_keyframes": index.numel()}
    dense = dense_progress_labels(images[rows], episode[rows], min_change)
    target = torch.full((images.shape[0],), float("nan"))
    target[rows] = dense
    start = index[index + 5 * h < images.shape[0]]
    start = start[episode[start] == episode[start + 5 * h]]  # 5 steps left in the episode
    if start.numel() > 1:
        scores = []
        for part in start.split(256):
            z = nets.encode(images[part].to(device))
            for i in range(5):
                z = nets.transition(z, step_actions(action, part, i, h).to(device))
            scores.append(torch.sigmoid(nets.progress_logit(z)).cpu())
        out["val_progress_spearman_5"] = spearman(torch.cat(scores), target[start + 5 * h])
    return out


def held_out_errors(nets, images, action, episode, state, max_starts: int) -> dict:
    """The trainer's held-out image (and state) metrics of the episodes in these rows:
    :func:`image_rollout_errors` over 5 model steps, at most ``max_starts`` windows."""
    e = image_rollout_errors(nets, images, action, episode, 5, max_starts, state=state)
    out = {
        "val_mse_1": e["image"][0],
        "val_mse_1_copy_last": e["image_copy_last"][0],
        "val_mse_5": e["image"][4],
        "val_mse_5_copy_last": e["image_copy_last"][4],
    }
    if "state" in e:
        out.update(
            val_state_mse_1=e["state"][0],
            val_state_mse_1_copy_last=e["state_copy_last"][0],
            val_state_mse_5=e["state"][4],
            val_state_mse_5_copy_last=e["state_copy_last"][4],
        )
    return {
        **out,
        "val_mse_per_step": e["image"],
        "val_mse_per_step_copy_last": e["image_copy_last"],
        "val_action_effect_5": e["action_effect"],
        "val_windows": e["windows"],
    }
