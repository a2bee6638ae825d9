"""Proposals of the MCTS children: eq. 2's Top-k of the KDE prior, or Gaussian noise.

Examples:
    >>> from vlar_torchrl.components import ProposalSpec
    >>> ProposalSpec.choices()
    ('gaussian', 'kde')
    >>> ProposalSpec.from_dict({"type": "gaussian", "std": 0.2})
    GaussianProposalSpec(type='gaussian', std=0.2)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vlar_torchrl.gaussian_proposal import GaussianProposal

from .base import ComponentSpec
from .prior import PriorSpec

__all__ = ["GaussianProposalSpec", "KDEProposalSpec", "ProposalSpec"]


@dataclass
class ProposalSpec(ComponentSpec):
    """Where a node's children come from: ``build(world_model, prior, chunk_size=)``
    returns a module with the prior's ``expand`` contract."""

    kind = "proposal"

    def build(self, world_model, prior: PriorSpec | None, *, chunk_size: int | None = None):
        raise NotImplementedError


@ProposalSpec.register_subclass("kde")
@dataclass
class KDEProposalSpec(ProposalSpec):
    """The k nearest of N samples of the reasoner's KDE prior (eq. 2); it needs the
    reasoner's ``prior``."""

    def build(self, world_model, prior: PriorSpec | None, *, chunk_size: int | None = None):
        if prior is None:
            raise ValueError(
                'the KDE proposal needs "prior": a saved prior or a LeRobot dataset folder '
                '(or choose "proposal": "gaussian", or "planner": "cem"/"mppi")'
            )
        return prior.build(chunk_size=chunk_size or 1)


@ProposalSpec.register_subclass("gaussian")
@dataclass
class GaussianProposalSpec(ProposalSpec):
    """The node's action plus ``std`` Gaussian noise, clipped to the action bounds
    (:class:`~vlar_torchrl.gaussian_proposal.GaussianProposal`); no prior."""

    std: float = 0.1

    def validate(self) -> None:
        if not (self.std > 0 and math.isfinite(self.std)):
            raise ValueError(f"std must be finite and > 0, got {self.std}")

    def build(self, world_model, prior: PriorSpec | None, *, chunk_size: int | None = None):
        dim = math.prod(world_model.action_spec.shape)
        space = world_model.action_spec.space
        return GaussianProposal(dim, self.std, space.low.flatten(), space.high.flatten())
