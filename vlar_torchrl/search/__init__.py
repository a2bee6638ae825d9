"""Batched Monte Carlo Tree Search over world models (sec. 3.2, Algorithm 1).

* :mod:`~vlar_torchrl.search.tree`: the trees as preallocated ``[B, nodes]`` tensors;
* :mod:`~vlar_torchrl.search.phases`: selection (eq. 5), expansion records, backup
  (eq. 4) and the root's choice, as batched functions;
* :mod:`~vlar_torchrl.search.counter_rng`: batch-invariant random draws;
* :mod:`~vlar_torchrl.search.planner`: :class:`MCTSPlanner`, the TensorDict module.
"""

from __future__ import annotations

from .planner import SEARCH_MODES, MCTSConfig, MCTSPlanner
from .tree import Tree

__all__ = ["MCTSConfig", "MCTSPlanner", "SEARCH_MODES", "Tree"]
