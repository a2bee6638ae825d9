"""The options of the two tree searches, as dataclasses with ``validate()``.

* :class:`MCTSConfig`: :class:`~vlar_torchrl.search.MCTSPlanner` (Algorithm 1, the
  ``paper`` preset);
* :class:`HorizonConfig`: :class:`~vlar_torchrl.search.horizon.HorizonPlanner` (the
  horizon search).

Both are importable from their planner's module as before.

Examples:
    >>> from vlar_torchrl.search.config import HorizonConfig, MCTSConfig
    >>> MCTSConfig(max_depth=2).num_expansions
    2
    >>> HorizonConfig(horizon=4, continuation=4, num_children=4).world_model_steps_per_decision
    32
    >>> MCTSConfig(num_children=9, num_samples=8).validate()
    Traceback (most recent call last):
    ...
    ValueError: num_children=9 > num_samples=8: Top-k keeps k of the N drawn candidates, ...
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar

from . import phases

__all__ = ["RECORD_IMAGES", "SEARCH_MODES", "HorizonConfig", "MCTSConfig"]

SEARCH_MODES = ("descent", "standard")
RECORD_IMAGES = ("none", "chosen", "children")


@dataclass
class MCTSConfig:
    """Options of :class:`MCTSPlanner` (the `paper` preset); the defaults are docs/algorithm.md's.

    Attributes:
        num_samples: N, candidates drawn from the prior per expansion (eq. 2).
        num_children: k, children kept per expansion (Top-k nearest the node's action).
        max_depth: MaxDepth: levels of expansion below the root.
        mode: ``"descent"`` is Algorithm 1 as written: one path, each depth expanding the
            child selected at the previous one (``k * max_depth`` world-model steps).
            ``"standard"`` runs ``num_simulations`` simulations, each descending from the
            root by eq. 5 to a leaf (at most ``max_depth`` deep) and expanding it.
        num_simulations: S, for ``"standard"`` (``None``: ``max_depth``, the same number
            of world-model steps as ``"descent"``).
        exploration: c of eq. 5.
        q_normalization: ``"minmax"`` (Q rescaled by the min and max Q of the tree before
            eq. 5, as MuZero does, so ``c`` is relative to the spread of the values rather
            than to their absolute scale) or ``"none"`` (eq. 5 as written, the paper's).
            The one default that differs from the paper (docs/algorithm.md): with a
            shaped-reward value a few steps ahead, sibling Q values differ by about
            1e-3, so eq. 5's bonus (of order c = 0.71) alone picks the path, by prior
            count; on mw-dev with the simulator and the oracle value, 160 paired
            episodes, the drifting expert
            succeeded 50.6%, the reasoner 54.4% with ``"none"`` and 56.9% with
            ``"minmax"``.
        visit_prior: ``"kde"`` (sec. 3.3: a child's prior count is ``k p(a) / sum p``
            over its siblings) or ``"uniform"`` (1 per evaluated child).
        include_proposal: the base policy's proposal is always one of the root's k
            children (the search can only add options to the VLA's, never remove it).
        root_selection: ``"q"`` (highest Q, Algorithm 1) or ``"visits"``.
        time_budget_s: wall-clock budget per decision; the search stops expanding when it
            is spent and returns the best action found so far (``None``: no budget).
        seed: seed of the search's random draws.
        record_images: which imagined frames go into the statistics when the world model's
            state holds an image (the planner's ``image_key``): ``"chosen"`` the frame of
            the returned root child (``chosen_image``), ``"children"`` also those of all
            root children (``child_image``), ``"none"`` no frames.
    """

    num_samples: int = 256
    num_children: int = 8
    max_depth: int = 3
    mode: str = "descent"
    num_simulations: int | None = None
    exploration: float = 1.0 / math.sqrt(2.0)
    q_normalization: str = "minmax"
    visit_prior: str = "kde"
    include_proposal: bool = True
    root_selection: str = "q"
    time_budget_s: float | None = None
    seed: int = 0
    record_images: str = "chosen"

    def validate(self) -> None:
        if self.mode not in SEARCH_MODES:
            raise ValueError(f"mode must be one of {SEARCH_MODES}, got {self.mode!r}")
        for name in ("num_samples", "num_children", "max_depth"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_children > self.num_samples:
            raise ValueError(
                f"num_children={self.num_children} > num_samples={self.num_samples}: "
                "Top-k keeps k of the N drawn candidates, so k must be at most N"
            )
        if self.num_simulations is not None and self.num_simulations < 1:
            raise ValueError(f"num_simulations must be >= 1, got {self.num_simulations}")
        phases.validate_selection(self.exploration, self.q_normalization, self.visit_prior)
        if self.root_selection not in phases.ROOT_RULES:
            raise ValueError(
                f"root_selection must be one of {phases.ROOT_RULES}, got {self.root_selection!r}"
            )
        if self.time_budget_s is not None and not self.time_budget_s >= 0:
            raise ValueError(f"time_budget_s must be >= 0 or None, got {self.time_budget_s}")
        if self.record_images not in RECORD_IMAGES:
            raise ValueError(
                f"record_images must be one of {RECORD_IMAGES}, got {self.record_images!r}"
            )

    @property
    def num_expansions(self) -> int:
        if self.mode == "descent":
            return self.max_depth
        return self.num_simulations if self.num_simulations is not None else self.max_depth


@dataclass
class HorizonConfig:
    """Options of :class:`HorizonPlanner`.

    Attributes:
        horizon: H, control steps per tree edge (and between two decisions).
        continuation: R, steps of the base policy alone after a new child's edge.
        num_children: k, children per expansion: child 0 no correction, child 1 the
            node's own correction (at the root, the one the previous decision executed),
            the others seeded directions (:func:`~.corrections.direction_corrections`).
        num_expansions: expansions per decision: the first expands the root, each later
            one descends from the root by eq. 5 (``c`` = 1/sqrt(2) on min-max normalised
            Q, a uniform visit prior) to a leaf (at most ``max_depth`` deep) and expands
            it.
        max_depth: levels of edges below the root.
        scales: norms of the corrections (in action units), cycled over the children.
        correction_dims: indices of the action dims that get corrected (``None``: all).
        min_improvement: the root child with the highest Q replaces the base policy's
            (child 0) only if its Q is higher by more than this.
        value_weight: w: a leaf the world model predicts to succeed scores 1, any other
            w times its best value along its edge and continuation. At 1 the value and
            predicted success share one scale; below 1 a predicted success outranks every
            value, and with ``min_improvement`` m a correction that reaches no success
            replaces the base's only where its value is higher by more than m / w (a
            learned value's noise then moves nothing; 0: predicted success alone).

            ``None`` (the default of both): the gate follows the value the planner is
            given (:meth:`for_value`): 0.1 and 0.5 for a learned value (ungated, the main
            job's learned value broke 19 of its 40 layouts, gated none: BENCHMARKS.md
            section 5), 0 and 1 for an exact one (the simulator's oracle reward).
        seed: seed of the search's random draws.
    """

    #: options removed since, with the value the search still runs (a saved reasoner or
    #: a JSON option that names one at that value is read as before; another value is
    #: refused): each measured no better than the default (BENCHMARKS.md section 2,
    #: "The horizon search's ablations": the KDE's candidates, no previous correction;
    #: section 0: the correction held through the continuation; section 1: a predicted
    #: success scored by its probability; section 5: the disagreement penalty), or eq.
    #: 5's selection options, which only a deeper tree reads and no table varies
    REMOVED_OPTIONS: ClassVar[dict] = {
        "source": "directions",
        "num_samples": 64,
        "keep_previous": True,
        "leaf_score": "max",
        "continue_with": "base",
        "exploration": 1.0 / math.sqrt(2.0),
        "q_normalization": "minmax",
        "visit_prior": "uniform",
        "success_margin": 0.0,
        "disagreement_penalty": 0.0,
    }

    horizon: int = 8
    continuation: int = 16
    num_children: int = 8
    num_expansions: int = 1
    max_depth: int = 1
    scales: tuple[float, ...] = (0.5,)
    correction_dims: tuple[int, ...] | None = (0, 1, 2)
    min_improvement: float | None = None
    value_weight: float | None = None
    seed: int = 0

    #: the gate of a learned value and of an exact one (see ``value_weight``)
    GATES: ClassVar[dict] = {
        "learned": {"min_improvement": 0.1, "value_weight": 0.5},
        "exact": {"min_improvement": 0.0, "value_weight": 1.0},
    }

    def for_value(self, value) -> HorizonConfig:
        """This config with the gate that ``value`` needs where it is ``None``: the exact
        one for a value that says it is exact (``value.exact``, the simulator's oracle
        reward), the learned one for any other.

        Example:
            >>> from vlar_torchrl.values import OracleRewardValue
            >>> HorizonConfig().for_value(OracleRewardValue()).min_improvement
            0.0
            >>> HorizonConfig(value_weight=1.0).for_value(object())
            HorizonConfig(horizon=8, ..., min_improvement=0.1, value_weight=1.0, seed=0)
        """
        gate = self.GATES["exact" if getattr(value, "exact", False) else "learned"]
        unset = {name: v for name, v in gate.items() if getattr(self, name) is None}
        return dataclasses.replace(self, **unset)

    def validate(self) -> None:
        for name in ("horizon", "num_children", "num_expansions", "max_depth"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if (
            isinstance(self.continuation, bool)
            or not isinstance(self.continuation, int)
            or self.continuation < 0
        ):
            raise ValueError(f"continuation must be an integer >= 0, got {self.continuation!r}")
        scales = tuple(self.scales)
        if not scales or not all(math.isfinite(s) and s > 0 for s in scales):
            raise ValueError(f"scales must be finite numbers > 0, got {self.scales!r}")
        gap = self.min_improvement
        if gap is not None and not (gap >= 0 and math.isfinite(gap)):
            raise ValueError(f"min_improvement must be >= 0, got {gap}")
        weight = self.value_weight
        if weight is not None and (isinstance(weight, bool) or not (0.0 <= weight <= 1.0)):
            raise ValueError(f"value_weight must be a number in [0, 1], got {weight!r}")

    @property
    def world_model_steps_per_decision(self) -> int:
        """Most world-model steps of one decision: ``num_expansions * k * (H + R)``."""
        return self.num_expansions * self.num_children * (self.horizon + self.continuation)
