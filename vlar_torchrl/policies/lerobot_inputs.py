"""From TorchRL tensordict entries to a LeRobot policy's inputs, and its actions back.

:func:`read_inputs` reads every input feature of the policy from its tensordict key and
checks its shape; :func:`read_tasks` the instruction, one string per env;
:func:`lerobot_batch` stacks per-env frames into the batch LeRobot's preprocessor takes
(uint8 images to floats in [0, 1], the task repeated per observation step);
:func:`action_bounds` and :func:`clip` keep actions inside an env's action spec.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from vlar_torchrl.policies.lerobot_inputs import read_tasks
    >>> td = TensorDict({"language_instruction": "Reach"}, batch_size=[2])
    >>> read_tasks(td, "language_instruction", 2)
    ['Reach', 'Reach']
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from tensordict import NestedKey, TensorDictBase

from vlar_torchrl.checks import image_as_float

__all__ = ["action_bounds", "clip", "lerobot_batch", "read_inputs", "read_tasks"]


def read_inputs(
    td: TensorDictBase, inputs: Mapping[str, NestedKey], features: Mapping, name: str
) -> dict[str, torch.Tensor]:
    """The raw inputs ``{feature: [N, ...]}`` of a flat ``[N]`` tensordict, read from
    ``inputs[feature]`` and checked against the policy's ``features`` (``name``: the
    policy, for error messages)."""
    n = td.batch_size[0]
    out = {}
    for feature, key in inputs.items():
        if key not in td.keys(True, True):
            raise KeyError(f"{name} reads {feature} from {key!r}, which is not in the input")
        value = td.get(key)
        shape = tuple(features[feature].shape)
        if tuple(value.shape[1:]) != shape:
            raise ValueError(
                f"{name} expects {feature} of shape {list(shape)} per env, but {key!r} "
                f"has {list(value.shape[1:])}"
                + (
                    f": render {shape[-1]} px images (--env.image-size {shape[-1]})"
                    if len(shape) == 3
                    else ""
                )
            )
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{key!r} has non-finite values (NaN or inf)")
        out[feature] = value.reshape(n, *shape)
    return out


def read_tasks(td: TensorDictBase, instruction_key: NestedKey | None, n: int) -> list[str] | None:
    """The ``n`` instructions (LeRobot's ``"task"``) at ``instruction_key``: one string
    repeated, or one per env; ``None`` without a key or an entry."""
    if instruction_key is None:
        return None
    value = td.get(instruction_key, None)
    if value is None:
        return None
    if isinstance(value, str):
        return [value] * n
    value = value.tolist() if hasattr(value, "tolist") else list(value)
    flat = list(_flatten(value))
    if len(flat) == 1 and n != 1:
        flat = flat * n
    return flat


def _flatten(value):
    for item in value:
        if isinstance(item, (list, tuple)):
            yield from _flatten(item)
        else:
            yield item


def lerobot_batch(
    frames: dict[str, torch.Tensor],
    tasks: list[str] | None,
    features: Mapping,
    n_obs: int,
    device: torch.device,
) -> dict:
    """LeRobot's raw batch from frames ``{feature: [N, n_obs, ...]}``: each feature
    flattened to ``[N * n_obs, ...]`` floats on ``device`` (uint8 images divided by
    255) and, with ``tasks``, ``"task"`` with each env's instruction per observation step."""
    batch = {}
    for feature, value in frames.items():
        value = value.reshape(value.shape[0] * n_obs, *value.shape[2:]).to(device)
        if features[feature].type.value == "VISUAL":
            value = image_as_float(value, feature)
        batch[feature] = value.float() if not value.is_floating_point() else value
    if tasks is not None:
        batch["task"] = [t for t in tasks for _ in range(n_obs)]
    return batch


def action_bounds(spec, action_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)`` ``[A]`` of a bounded action spec; infinite without one."""
    space = getattr(spec, "space", None) if spec is not None else None
    low = getattr(space, "low", None)
    high = getattr(space, "high", None)
    if low is None or high is None:
        inf = torch.full((action_dim,), math.inf)
        return -inf, inf
    return (
        low.detach().cpu().float().reshape(-1, action_dim)[0],
        high.detach().cpu().float().reshape(-1, action_dim)[0],
    )


def clip(action: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """``action`` clipped to ``[low, high]`` (on the action's device)."""
    low, high = low.to(action.device), high.to(action.device)
    return torch.maximum(torch.minimum(action, high), low)
