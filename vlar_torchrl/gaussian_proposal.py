"""Gaussian candidates around a node's action: the sampling ablation of the KDE prior.

The paper proposes children by eq. 2, the k nearest of N samples of a KDE fitted on
offline actions (:class:`~vlar_torchrl.prior.KDEPrior`). Its ablation (and best-of-N
re-rankers such as V-GPS and RoboMonkey) perturb the policy's action with Gaussian noise
instead: child ``j = clip(a + sigma * eps_j)``, ``eps_j ~ N(0, I)``. This module has the
prior's ``expand`` contract, so :class:`~vlar_torchrl.search.MCTSPlanner` takes either.

Examples:
    >>> import torch
    >>> from vlar_torchrl.gaussian_proposal import GaussianProposal
    >>> proposal = GaussianProposal(dim=4, std=0.1, low=-1.0, high=1.0)
    >>> children, log_prob = proposal.expand(torch.zeros(2, 4), 8, 3, include_anchor=True,
    ...                                      generator=torch.Generator().manual_seed(0))
    >>> children.shape, log_prob.shape, bool((children[:, 0] == 0).all())
    (torch.Size([2, 3, 4]), torch.Size([2, 3]), True)
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["GaussianProposal"]


class GaussianProposal(nn.Module):
    """``k`` children ``clip(anchor + std * eps)`` of each anchor, ``eps ~ N(0, I)``.

    Unlike the KDE's Top-k, nothing is drawn and discarded: of ``num_samples`` normal
    draws per anchor (the same noise stream the KDE would use, so the two see the same
    random numbers) the first ``k`` are used. ``log_prob`` of a child is the Gaussian's
    log density around its anchor, which is what the planner's visit prior (sec. 3.3)
    normalises over siblings.

    Args:
        dim: the flattened action's size.
        std: sigma, one float or one per dimension.
        low, high: bounds the children are clipped to (floats or ``[dim]``; None: none).
    """

    tasks = None  # one proposal for every task: the planner passes no task index

    def __init__(
        self,
        dim: int,
        std: float | torch.Tensor = 0.1,
        low: float | torch.Tensor | None = -1.0,
        high: float | torch.Tensor | None = 1.0,
    ):
        super().__init__()
        std = torch.as_tensor(std, dtype=torch.float32).expand(dim).clone()
        if not bool((std > 0).all()) or not bool(torch.isfinite(std).all()):
            raise ValueError(f"std must be finite and > 0, got {std.tolist()}")
        self.dim = dim
        self.register_buffer("std", std)
        inf = torch.full((dim,), math.inf)
        self.register_buffer("low", -inf if low is None else torch.as_tensor(low).expand(dim))
        self.register_buffer("high", inf if high is None else torch.as_tensor(high).expand(dim))

    @property
    def device(self) -> torch.device:
        return self.std.device

    def task_index(self, instructions) -> None:
        return None

    def log_prob_around(self, x: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        """Log density of ``N(anchor, diag(std^2))`` at ``x [..., D]``."""
        z = (x - anchor) / self.std
        return (
            -0.5 * z.square().sum(-1)
            - self.std.log().sum()
            - 0.5 * self.dim * math.log(2 * math.pi)
        )

    def expand(
        self,
        anchor: torch.Tensor,
        num_samples: int,
        num_children: int,
        *,
        task=None,
        generator: torch.Generator | None = None,
        noise: tuple[torch.Tensor, torch.Tensor] | None = None,
        include_anchor: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(children [*B, k, D], log_prob [*B, k])``, child 0 the anchor with
        ``include_anchor``; ``noise`` is the KDE's ``(uniform, normal)`` (uniform unused)."""
        if anchor.shape[-1] != self.dim:
            raise ValueError(f"anchor must be [..., {self.dim}], got {tuple(anchor.shape)}")
        batch = anchor.shape[:-1]
        kept = num_children - 1 if include_anchor else num_children
        if num_children < 1 or kept > num_samples:
            raise ValueError(
                f"num_children={num_children} with num_samples={num_samples}: k must be in "
                "[1, N] (N + 1 with include_anchor)"
            )
        if noise is None:
            normal = torch.randn(
                *batch, num_samples, self.dim, generator=generator, device=anchor.device
            )
        else:
            normal = noise[1]
            if tuple(normal.shape) != (*batch, num_samples, self.dim):
                raise ValueError(
                    f"noise normal must be {(*batch, num_samples, self.dim)}, got "
                    f"{tuple(normal.shape)}"
                )
        std = self.std.to(anchor.device)
        children = anchor[..., None, :] + std * normal[..., :kept, :].to(anchor.dtype)
        if include_anchor:
            children = torch.cat([anchor[..., None, :], children], dim=-2)
        children = torch.maximum(torch.minimum(children, self.high), self.low)
        return children, self.log_prob_around(children, anchor[..., None, :])

    def extra_repr(self) -> str:
        return f"dim={self.dim}, std={self.std.tolist()}"
