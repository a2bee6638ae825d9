"""The bounds an executed action is clipped to, read from a TorchRL action spec.

Examples:
    >>> from torchrl.data import Bounded
    >>> from vlar_torchrl.search.bounds import action_bounds
    >>> low, high = action_bounds(Bounded(-1.0, 1.0, shape=(2,)))
    >>> low.tolist(), high.tolist()
    ([-1.0, -1.0], [1.0, 1.0])
"""

from __future__ import annotations

import math

import torch

__all__ = ["action_bounds"]


def action_bounds(spec) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)`` float32 CPU tensors of a spec's box, or infinities where it has none."""
    space = getattr(spec, "space", None)
    low = getattr(space, "low", None)
    high = getattr(space, "high", None)
    if low is None or high is None:
        inf = torch.full(tuple(spec.shape), math.inf)
        return -inf, inf
    return low.detach().cpu().float(), high.detach().cpu().float()
