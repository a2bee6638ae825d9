"""The state of one decision's horizon search: its tree and what its loop carries.

:class:`~vlar_torchrl.search.horizon.HorizonPlanner` allocates one per call of
``search`` (for its B roots) and passes it through selection, expansion and backup.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .base import RepeatedValues
from .tree import Tree

__all__ = ["HorizonSearchState"]


@dataclass
class HorizonSearchState:
    """The state of one decision's search loop over its B roots."""

    tree: Tree
    proposal: torch.Tensor  # [B, A] the base policy's action at the root
    rng: torch.Tensor
    non_tensor: dict
    active: torch.Tensor
    fallback: torch.Tensor
    expansions: torch.Tensor
    wm_steps: torch.Tensor  # [B] world-model steps made
    all_rows: torch.Tensor
    root: torch.Tensor  # [B] zeros: every selection starts at the root
    state_leaves: list  # the tree's state entries, as imagine() records them
    repeated: RepeatedValues
    start: float
    model_time: float = 0.0
    value_time: float = 0.0
