"""Train the visuomotor base policy by behaviour cloning on LeRobot demonstrations.

Every frame ``t`` is a sample: image, state and instruction in, the H actions
``a_t .. a_{t+H-1}`` of its episode out (a chunk running past the episode's end is
padded with the last action and the padding is left out of the loss). The loss is the
MSE of the chunk, computed by TorchRL's ``BCLoss`` with its ``pad_mask`` (see
:func:`chunk_bc_loss`). Images get a random shift of up to ``shift`` pixels (replicate
padding, then a random crop), the usual augmentation for behaviour cloning from pixels.
Episodes are split into train and held-out sets (seeded); the held-out action error is
reported next to the error of always predicting the training mean action. Runs write
into ``<out>.partial``, checkpoint, and resume (see :mod:`vlar_torchrl.trainers.run_dir`).

Examples:
    >>> from vlar_torchrl.trainers.policy import TrainPolicyConfig
    >>> TrainPolicyConfig().policy.chunk_size
    4
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.objectives import BCLoss

from vlar_torchrl.data import read_columns, read_images
from vlar_torchrl.policies.visuomotor import VisuomotorConfig, VisuomotorPolicy

from .run_dir import RunDir, TrainingOptions, held_out_episodes

__all__ = [
    "TrainPolicyConfig",
    "chunk_bc_loss",
    "chunk_step_mse",
    "chunk_targets",
    "random_shift",
    "train_policy",
]

RUN_CONFIG = "train_policy_config.json"


@dataclass
class TrainPolicyConfig(TrainingOptions):
    """A behaviour-cloning run of the visuomotor policy (plus :class:`TrainingOptions`).

    Attributes:
        data: one or more LeRobot dataset folders (``observation.image``,
            ``observation.state``, ``action`` and the task strings).
        out: the folder of the trained policy (must not exist, unless resuming).
        policy: the architecture; its ``instructions`` come from the data.
        shift: pixels of random-shift augmentation (0: none).
    """

    data: tuple[Path, ...] = (Path("data/mw-dev"),)
    out: Path = Path("runs/policy")
    policy: VisuomotorConfig = field(default_factory=VisuomotorConfig)
    shift: int = 4
    steps: int = 5000
    batch_size: int = 64
    lr: float = 3e-4

    def validate(self) -> None:
        self.policy.validate()
        self.validate_training()
        if self.shift < 0:
            raise ValueError(f"shift must be >= 0, got {self.shift}")
        if self.policy.instructions:
            raise ValueError(
                "policy.instructions is filled in from the data's task strings; leave it empty"
            )


def chunk_targets(action: torch.Tensor, episode: torch.Tensor, horizon: int):
    """The ``[n, H, A]`` chunks starting at every frame and their ``[n, H]`` validity mask
    (steps past the episode's end repeat its last action and are masked out)."""
    n = action.shape[0]
    steps = torch.arange(n).unsqueeze(1) + torch.arange(horizon)
    clipped = steps.clamp(max=n - 1)
    valid = (steps < n) & (episode[clipped] == episode.unsqueeze(1))
    # the last frame of the episode, for padding: the last valid index of each row
    last = torch.where(valid, clipped, torch.full_like(clipped, -1)).max(1, keepdim=True).values
    index = torch.where(valid, clipped, last)
    return action[index], valid


def chunk_step_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The squared error of each step of ``[N, H, A]`` chunks, averaged over the action's
    ``A`` values: ``[N, H]``."""
    return ((pred - target) ** 2).mean(-1)


class _ChunkActor(torch.nn.Module):
    """The policy's network with its image last, so that a state-only policy's module
    reads no image entry."""

    def __init__(self, net: torch.nn.Module):
        super().__init__()
        self.net = net

    def forward(self, state, task, image=None):
        return self.net(image, state, task)


def chunk_bc_loss(net: torch.nn.Module, *, image: bool) -> BCLoss:
    """TorchRL's ``BCLoss`` on the policy network ``net``'s chunks: the mean of
    :func:`chunk_step_mse` over the steps that are not padding.

    It reads ``"state"`` ``[N, S]``, ``"task"`` ``[N]`` (instruction indices), ``"image"``
    ``[N, 3, S, S]`` (when ``image``), the target chunk ``"action"`` ``[N, H, A]`` and
    ``"action_is_pad"`` ``[N, H]`` (``True``: a step past the episode's end), and writes
    ``"loss_bc"``.

    The loss function is the per-step MSE rather than BCLoss's elementwise ``"mse"``: both
    are the same mean (every step that counts has ``A`` values), but the per-step form sums
    the same numbers in the same order as the formula ``(err * valid).sum() /
    valid.sum()``, so training is bit for bit what it was before BCLoss.
    """
    in_keys = ["state", "task"] + (["image"] if image else [])
    actor = TensorDictModule(_ChunkActor(net), in_keys=in_keys, out_keys=["action"])
    with warnings.catch_warnings():  # torchrl's note about an annotation of its own class
        warnings.filterwarnings("ignore", message="The name target_actor_network_params")
        loss = BCLoss(actor, loss_function=chunk_step_mse)
    loss.set_keys(pad_mask="action_is_pad")
    return loss


def random_shift(images: torch.Tensor, shift: int, generator: torch.Generator) -> torch.Tensor:
    """Each ``[N, C, S, S]`` image moved by its own random offset of up to ``shift``
    pixels (edges replicated), batched with one gather."""
    if shift == 0:
        return images
    n, _, s, _ = images.shape
    padded = torch.nn.functional.pad(images.float(), (shift,) * 4, mode="replicate")
    offset = torch.randint(0, 2 * shift + 1, (n, 2), generator=generator)
    rows = (torch.arange(s) + offset[:, :1]).unsqueeze(-1)  # [N, S, 1]
    cols = (torch.arange(s) + offset[:, 1:]).unsqueeze(1)  # [N, 1, S]
    out = padded[torch.arange(n).reshape(n, 1, 1), :, rows, cols]  # [N, S, S, C]
    return out.permute(0, 3, 1, 2).to(images.dtype)


def _data(cfg: TrainPolicyConfig) -> dict:
    extra = ["observation.state", "action"]
    if cfg.policy.use_image:
        cols = read_images(cfg.data, "observation.image", extra=extra)
        size = tuple(cols["observation.image"].shape[1:])
        want = (3, cfg.policy.image_size, cfg.policy.image_size)
        if size != want:
            raise ValueError(
                f"the dataset's images are {size}, the policy's image_size is "
                f"{cfg.policy.image_size}: pass --policy.image-size {size[-1]}"
            )
        return cols
    return read_columns(cfg.data, extra)


def train_policy(cfg: TrainPolicyConfig, *, progress: bool = True) -> dict:
    """Train (or resume) the policy; returns held-out errors, times and the folder."""
    cfg.validate()
    run = RunDir.for_config(cfg, RUN_CONFIG, data=cfg.data)
    t0 = time.perf_counter()
    cols = _data(cfg)
    state, action = cols["observation.state"], cols["action"]
    episode, task = cols["episode_index"], cols["task_index"]
    images = cols.get("observation.image")
    pc = cfg.policy
    if state.shape[1] != pc.state_dim or action.shape[1] != pc.action_dim:
        raise ValueError(
            f"the dataset has states of {state.shape[1]} and actions of {action.shape[1]} "
            f"values; the policy expects {pc.state_dim} and {pc.action_dim} "
            "(--policy.state-dim, --policy.action-dim)"
        )
    config = VisuomotorConfig(**{**pc.__dict__, "instructions": list(cols["tasks"])})
    target, valid = chunk_targets(action, episode, pc.chunk_size)
    held = held_out_episodes(episode, cfg.val_fraction, torch.Generator().manual_seed(cfg.seed))
    is_val = torch.isin(episode, held)
    train_rows, val_rows = (~is_val).nonzero().squeeze(1), is_val.nonzero().squeeze(1)

    torch.manual_seed(cfg.seed)
    policy = VisuomotorPolicy(config)
    net = policy.net
    net.state_mean.copy_(state[train_rows].mean(0))
    net.state_std.copy_(state[train_rows].std(0).clamp_min(1e-3))
    optim = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    g = torch.Generator().manual_seed(cfg.seed + 1)
    bc_loss = chunk_bc_loss(net, image=images is not None)

    def batch_loss(rows: torch.Tensor, augment: bool) -> torch.Tensor:
        batch = {
            "state": state[rows],
            "task": task[rows],
            "action": target[rows],
            "action_is_pad": ~valid[rows],
        }
        if images is not None:
            image = images[rows]
            batch["image"] = random_shift(image, cfg.shift, g) if augment else image
        return bc_loss(TensorDict(batch, batch_size=[rows.numel()]))["loss_bc"]

    def loss_fn():
        rows = train_rows[torch.randint(0, train_rows.numel(), (cfg.batch_size,), generator=g)]
        return batch_loss(rows, augment=True)

    run.fit(net, optim, g, loss_fn, cfg, desc="train policy", progress=progress)
    with torch.no_grad():
        preds = []
        for rows in val_rows.split(1024):
            image = None if images is None else images[rows]
            preds.append(net(image, state[rows], task[rows]).clamp(-1, 1))
        pred = torch.cat(preds)
    first = target[val_rows, 0]
    mean_action = action[train_rows].mean(0)
    metrics = {
        "val_action_mse": float(((pred[:, 0] - first) ** 2).mean()),
        "val_action_mse_mean_baseline": float(((mean_action - first) ** 2).mean()),
        "val_chunk_mse": float(
            (chunk_step_mse(pred, target[val_rows]) * valid[val_rows]).sum() / valid[val_rows].sum()
        ),
        "train_frames": int(train_rows.numel()),
        "val_frames": int(val_rows.numel()),
        "val_episodes": int(held.numel()),
        "seconds": time.perf_counter() - t0,
    }
    policy.save_pretrained(run.partial, extra={"metrics": metrics})
    return {"out": str(run.finish()), **metrics}
