"""Candidate corrections of a tree edge: what the horizon search adds to the base policy.

A child of the horizon search (:mod:`vlar_torchrl.search.horizon`) is a correction ``c``
held for H closed-loop steps of the base policy: the world model steps
``clip(pi(s_t) + c)``. The candidates of one expansion are

* child 0: no correction (the base policy alone), so the search can only add options to
  the base policy's, never remove it;
* child 1, with ``keep_previous``: the correction of the node's own edge (at the root,
  the correction the last decision executed): once a correction works, keeping it is
  always on the table, which turns a receding-horizon search into a running estimate;
* the others, from one of two sources:

  * ``"directions"``: seeded random directions in the corrected action dims, at the
    scales of ``scales`` (children cycle through them), centred on the node's correction;
  * ``"kde"``: the KDE prior's samples (eq. 2's candidates, eq. 6's density) taken as
    actions ``a``; the correction towards ``a`` from the node's action, ``a - a_node``,
    rescaled to the next scale of ``scales``. The k - 1 kept are spread over the sorted
    distances (a mix of near and far Top-k, not only the nearest), and their density
    (the prior's ``expansion_log_prob``) gives the visit-count prior of sec. 3.3.

All draws are counter-based (:mod:`vlar_torchrl.search.counter_rng`): a root gets the
same candidates whatever batch it is searched in.

Examples:
    >>> import torch
    >>> from vlar_torchrl.search.corrections import direction_corrections
    >>> keys = torch.tensor([3, 4])
    >>> c = direction_corrections(keys, torch.zeros(2, 4), num_children=5,
    ...                           dims=torch.tensor([True, True, True, False]), scales=(0.5,))
    >>> c.shape, c[:, 0].abs().sum().item(), c[:, 1:, 3].abs().sum().item()
    (torch.Size([2, 5, 4]), 0.0, 0.0)
    >>> [round(float(x), 3) for x in c[0, 1:, :3].norm(dim=-1)]
    [0.5, 0.5, 0.5, 0.5]
"""

from __future__ import annotations

import torch

from . import counter_rng

__all__ = ["CORRECTION_SOURCES", "direction_corrections", "kde_corrections"]

CORRECTION_SOURCES = ("directions", "kde")


def _first_children(node: torch.Tensor, num_children: int, keep_previous: bool) -> list:
    """Child 0 (no correction) and, with ``keep_previous``, child 1 (the node's own)."""
    zeros = torch.zeros_like(node)
    fixed = [zeros]
    if keep_previous and num_children > 1:
        fixed.append(node)
    return fixed


def direction_corrections(
    keys: torch.Tensor,
    node: torch.Tensor,
    num_children: int,
    *,
    dims: torch.Tensor,
    scales: tuple[float, ...],
    keep_previous: bool = False,
) -> torch.Tensor:
    """``[R, k, A]`` corrections: none, (the node's own,) then ``node + s * u`` for seeded
    unit directions ``u`` in the ``dims`` subspace and the scales ``s`` of ``scales``.

    Args:
        keys: ``[R]`` int64 counter-RNG stream keys.
        node: ``[R, A]`` the correction of the node being expanded (zeros at a root that
            has none).
        num_children: k.
        dims: ``[A]`` bool, the action dims that get corrected.
        scales: norms of the random offsets, cycled over the children.
        keep_previous: child 1 is ``node`` itself.
    """
    fixed = _first_children(node, num_children, keep_previous)
    free = num_children - len(fixed)
    if free <= 0:
        return torch.stack(fixed[:num_children], 1)
    dims = dims.to(device=node.device)
    width = int(dims.sum())
    u = counter_rng.normal(keys, (free, width)).to(device=node.device, dtype=node.dtype)
    u = u / u.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    scale = torch.tensor(
        [scales[i % len(scales)] for i in range(free)], dtype=node.dtype, device=node.device
    )
    offsets = torch.zeros(*u.shape[:-1], node.shape[-1], dtype=node.dtype, device=node.device)
    offsets[..., dims] = u * scale[:, None]
    return torch.cat([torch.stack(fixed, 1), node[:, None] + offsets], 1)


def kde_corrections(
    prior,
    keys: torch.Tensor,
    node: torch.Tensor,
    anchor: torch.Tensor,
    num_children: int,
    num_samples: int,
    *,
    dims: torch.Tensor,
    scales: tuple[float, ...],
    task: torch.Tensor | None = None,
    keep_previous: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``([R, k, A] corrections, [R, k] log prior)`` from the KDE prior's samples.

    Draws ``num_samples`` actions from the prior (eq. 2's candidates), takes the direction
    from ``anchor + node`` (the node's corrected action) to each sample in the ``dims``
    subspace, keeps ``k - len(fixed)`` of them at evenly spread ranks of the sorted
    distance (near and far), and rescales each to a norm from ``scales``. Their log prior
    is the KDE density (eq. 6) of the sample; the fixed children get the density of the
    node's corrected action.
    """
    fixed = _first_children(node, num_children, keep_previous)
    free = num_children - len(fixed)
    uniform = counter_rng.uniform(keys, (num_samples,))
    normal = counter_rng.normal(counter_rng.stream_key(keys, 1), (num_samples, prior.dim))
    samples = prior.sample_with_noise(uniform, normal, task).to(node)  # [R, N, A]
    here = anchor + node
    delta = (samples - here[:, None]) * dims.to(node)
    dist = delta.norm(dim=-1)
    order = dist.argsort(dim=-1)
    if free > 0:
        ranks = torch.linspace(0, num_samples - 1, free, device=node.device).round().long()
        picked = order[:, ranks]  # [R, free]
        direction = torch.take_along_dim(delta, picked[..., None], dim=-2)
        direction = direction / direction.norm(dim=-1, keepdim=True).clamp(min=1e-12)
        scale = torch.tensor(
            [scales[i % len(scales)] for i in range(free)], dtype=node.dtype, device=node.device
        )
        free_kids = node[:, None] + direction * scale[:, None]
        chosen = torch.take_along_dim(samples, picked[..., None], dim=-2)
    else:
        free_kids = node[:, None][:, :0]
        chosen = samples[:, :0]
    kids = torch.cat([torch.stack(fixed, 1)[:, :num_children], free_kids], 1)
    fixed_actions = here[:, None].expand(-1, min(len(fixed), num_children), -1)
    actions = torch.cat([fixed_actions, chosen], 1)
    child_task = None if task is None else task[:, None]
    # the density expansions use (KDEPrior's, exact or over a fixed number of points)
    density = getattr(prior, "expansion_log_prob", prior.log_prob)
    log_prior = density(actions, child_task)
    return kids, log_prior.to(node)
