"""Candidate corrections of a tree edge: what the horizon search adds to the base policy.

A child of the horizon search (:mod:`vlar_torchrl.search.horizon`) is a correction ``c``
held for H closed-loop steps of the base policy: the world model steps
``clip(pi(s_t) + c)``. The candidates of one expansion are

* child 0: no correction (the base policy alone), so the search can only add options to
  the base policy's, never remove it;
* child 1, with ``keep_previous``: the correction of the node's own edge (at the root,
  the correction the last decision executed): once a correction works, keeping it is
  always on the table, which turns a receding-horizon search into a running estimate;
* the others: seeded random directions in the corrected action dims, at the scales of
  ``scales`` (children cycle through them), centred on the node's correction. (The KDE
  prior's samples as directions gave the same 53 of 80 layouts: BENCHMARKS.md section
  2, "Candidate form".)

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

__all__ = ["direction_corrections"]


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
