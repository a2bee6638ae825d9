"""Per-env action queues and observation histories, carried in the tensordict.

LeRobot's ``select_action`` keeps one action queue (and, for Diffusion, one observation
history) for the whole batch. :class:`~vlar_torchrl.policies.LeRobotPolicy` keeps one per
env instead, under ``("lerobot", ...)`` in the tensordict, so rollouts and collectors
carry them: ``("lerobot", "actions")`` ``[N, K, A]`` is the chunk being executed,
``("lerobot", "action_index")`` ``[N]`` the next action in it (``K``: a new chunk is due),
``("lerobot", "step")`` ``[N]`` the steps taken this episode and ``("lerobot", "history",
FEATURE)`` ``[N, n_obs_steps, ...]`` the last raw inputs (only when ``n_obs_steps > 1``).
These functions read, restart and write them for a flat ``[N]`` tensordict.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from vlar_torchrl.policies.lerobot_queue import episode_start, read_queue
    >>> td = TensorDict({"step_count": torch.zeros(2, 1, dtype=torch.long)}, batch_size=[2])
    >>> episode_start(td, "is_init", "step_count").tolist()  # no queues yet: all start
    [True, True]
    >>> actions, index, step = read_queue(td, 4, 3, "the policy")
    >>> actions.shape, index.tolist(), step.tolist()  # empty queues: a chunk is due
    (torch.Size([2, 4, 3]), [4, 4], [0, 0])
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import NestedKey, TensorDictBase

__all__ = ["STATE", "episode_start", "queue_keys", "read_queue", "shift_history", "write_queue"]

#: the sub-tensordict of the queues
STATE = "lerobot"


def queue_keys(features: Iterable[str], n_obs: int) -> list[tuple]:
    """The keys of the queue state of a policy with input ``features``."""
    keys = [(STATE, "actions"), (STATE, "action_index"), (STATE, "step")]
    if n_obs > 1:
        keys += [(STATE, "history", f) for f in features]
    return keys


def episode_start(td: TensorDictBase, init_key: NestedKey, step_key: NestedKey) -> torch.Tensor:
    """``[N]`` bool, where an episode starts: where ``init_key`` is set, or else where
    ``step_key`` is 0; everywhere when the tensordict carries no queues yet."""
    n = td.batch_size[0]
    keys = td.keys(True, True)
    if (STATE, "action_index") not in keys:
        return torch.ones(n, dtype=torch.bool)
    if init_key in keys:
        return td.get(init_key).reshape(n, -1).any(-1).cpu()
    if step_key in keys:
        return (td.get(step_key).reshape(n, -1)[:, 0] == 0).cpu()
    raise KeyError(
        f"the action queues restart at each episode, but the tensordict has neither "
        f"{init_key!r} nor {step_key!r}: add torchrl.envs.InitTracker() (or "
        "StepCounter()) to the env"
    )


def read_queue(
    td: TensorDictBase, k: int, action_dim: int, name: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Copies (on the CPU) of the queues ``(actions [N, K, A], action_index [N], step
    [N])`` the tensordict carries, or empty ones (a chunk due, step 0) when it carries
    none; raises if they are another policy's (``name``: this one, for the message)."""
    n = td.batch_size[0]
    if (STATE, "action_index") in td.keys(True, True):
        actions = td.get((STATE, "actions")).clone().cpu()
        index = td.get((STATE, "action_index")).clone().cpu()
        step = td.get((STATE, "step")).clone().cpu()
        if tuple(actions.shape[1:]) != (k, action_dim):
            raise ValueError(
                f"the tensordict carries action queues of shape {list(actions.shape[1:])} "
                f"but {name} executes {k} actions of {action_dim} per chunk: "
                "another LeRobotPolicy's state; drop the ('lerobot', ...) entries"
            )
    else:
        actions = torch.zeros(n, k, action_dim)
        index = torch.full((n,), k, dtype=torch.long)
        step = torch.zeros(n, dtype=torch.long)
    return actions, index, step


def shift_history(
    td: TensorDictBase, frames: dict[str, torch.Tensor], start: torch.Tensor, n_obs: int
) -> dict[str, torch.Tensor]:
    """The observation histories ``{feature: [N, n_obs, ...]}`` after this step's
    ``frames`` ``{feature: [N, ...]}``: the carried history shifted by one, or the frame
    repeated ``n_obs`` times where an episode starts (``start``), as LeRobot's queues."""
    n = start.shape[0]
    history = {}
    for feature, value in frames.items():
        fresh = value.unsqueeze(1).expand(n, n_obs, *value.shape[1:])
        key = (STATE, "history", feature)
        if n_obs > 1 and key in td.keys(True, True):
            past = td.get(key).cpu()
            shifted = torch.cat([past[:, 1:], value.unsqueeze(1)], 1)
            # an episode's first frame fills its whole history (as LeRobot's queues)
            fresh = torch.where(start.reshape(n, *[1] * (fresh.dim() - 1)), fresh, shifted)
        history[feature] = fresh.contiguous()
    return history


def write_queue(
    td: TensorDictBase,
    action_key: NestedKey,
    action: torch.Tensor,
    actions: torch.Tensor,
    index: torch.Tensor,
    step: torch.Tensor,
    history: dict[str, torch.Tensor],
    n_obs: int,
    device: torch.device,
) -> TensorDictBase:
    """An empty tensordict like ``td`` holding the executed ``action`` and the queues
    advanced past it (``index`` and ``step`` + 1), on ``device``; the histories only when
    ``n_obs > 1``."""
    out = td.empty()
    out.set(action_key, action.to(device))
    out.set((STATE, "actions"), actions.to(device))
    out.set((STATE, "action_index"), (index + 1).to(device))
    out.set((STATE, "step"), (step + 1).to(device))
    if n_obs > 1:
        for feature, value in history.items():
            out.set((STATE, "history", feature), value.to(device))
    return out
