"""Batched Monte Carlo Tree Search over world models (sec. 3.2, Algorithm 1).

* :mod:`~vlar_torchrl.search.tree`: the trees as preallocated ``[B, nodes]`` tensors;
* :mod:`~vlar_torchrl.search.phases`: selection (eq. 5), expansion records, backup
  (eq. 4) and the root's choice, as batched functions;
* :mod:`~vlar_torchrl.search.counter_rng`: batch-invariant random draws;
* :mod:`~vlar_torchrl.search.planner`: :class:`MCTSPlanner`, the TensorDict module;
* :mod:`~vlar_torchrl.search.contract`: :class:`Planner`, the protocol every planner of
  the reasoner satisfies, and :class:`SearchStats`, the statistics they write.
"""

from __future__ import annotations

from .config import SEARCH_MODES
from .contract import (
    CorrectionPlanner,
    Planner,
    SearchStats,
    check_search_stats,
    empty_search_stats,
    search_stats,
)
from .planner import MCTSConfig, MCTSPlanner
from .tree import Tree

__all__ = [
    "CorrectionPlanner",
    "MCTSConfig",
    "MCTSPlanner",
    "Planner",
    "SEARCH_MODES",
    "SearchStats",
    "Tree",
    "check_search_stats",
    "empty_search_stats",
    "search_stats",
]
