"""The search tree as preallocated tensors ``[B, nodes, ...]`` (one tree per root).

Following google-deepmind/mctx, a batch of B trees is a handful of dense tensors whose
second dim indexes nodes, allocated once per decision; every phase of the search reads
and writes them with batched gathers and scatters. Node 0 is the root. An expansion
writes its k children to the next free contiguous block of k slots, so children of a
node are ``first_child + arange(k)``.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from vlar_torchrl.search.tree import Tree
    >>> root_state = TensorDict({"obs": torch.zeros(2, 3)}, batch_size=[2])
    >>> tree = Tree.allocate(root_state, root_action=torch.zeros(2, 4), num_children=8,
    ...                      num_expansions=3)
    >>> tree.num_nodes, tree.q.shape, tree.states["obs"].shape
    (25, torch.Size([2, 25]), torch.Size([2, 25, 3]))
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

__all__ = ["Tree", "UNEXPANDED"]

#: ``first_child`` of a node that has no children yet (and ``parent`` of the root).
UNEXPANDED = -1


@dataclass
class Tree:
    """B search trees of at most ``num_nodes`` nodes each.

    Attributes:
        action: ``[B, M, D]`` the (flattened) action that leads into each node; the root's
            is the base policy's proposal.
        log_prior: ``[B, M]`` log density of that action under the prior (eq. 6).
        prior_count: ``[B, M]`` the visit-count prior N(a) of sec. 3.3.
        visits: ``[B, M]`` real visits by selection (eq. 5).
        value: ``[B, M]`` the value estimate v_i of each node's state.
        q: ``[B, M]`` the backed-up value Q(o_i) of eq. 4.
        parent: ``[B, M]`` index of the parent node (``UNEXPANDED`` for the root).
        first_child: ``[B, M]`` index of the first of the node's k children, or
            ``UNEXPANDED``.
        depth: ``[B, M]`` depth of each node (root 0).
        terminal: ``[B, M]`` the world model ended the episode in this node.
        states: ``[B, M]`` TensorDict of the world model's state for each node.
        num_children: k.
    """

    action: torch.Tensor
    log_prior: torch.Tensor
    prior_count: torch.Tensor
    visits: torch.Tensor
    value: torch.Tensor
    q: torch.Tensor
    parent: torch.Tensor
    first_child: torch.Tensor
    depth: torch.Tensor
    terminal: torch.Tensor
    states: TensorDictBase
    num_children: int

    @classmethod
    def allocate(
        cls,
        root_state: TensorDictBase,
        root_action: torch.Tensor,
        num_children: int,
        num_expansions: int,
    ) -> Tree:
        """Trees for ``B = root_state.batch_size[0]`` roots with room for the given expansions."""
        batch = root_state.batch_size[0]
        nodes = 1 + num_children * num_expansions
        device = root_action.device
        dtype = root_action.dtype

        def full(value, dtype_=dtype):
            return torch.full((batch, nodes), value, dtype=dtype_, device=device)

        action = torch.zeros(batch, nodes, root_action.shape[-1], dtype=dtype, device=device)
        action[:, 0] = root_action
        states = root_state.unsqueeze(1).expand(batch, nodes).clone()
        return cls(
            action=action,
            log_prior=full(0.0),
            prior_count=full(0.0),
            visits=full(0.0),
            value=full(0.0),
            q=full(0.0),
            parent=full(UNEXPANDED, torch.long),
            first_child=full(UNEXPANDED, torch.long),
            depth=full(0, torch.long),
            terminal=full(False, torch.bool),
            states=states,
            num_children=num_children,
        )

    @property
    def batch_size(self) -> int:
        return self.q.shape[0]

    @property
    def num_nodes(self) -> int:
        return self.q.shape[1]

    def children(self, node: torch.Tensor) -> torch.Tensor:
        """``[B, k]`` indices of the children of ``node`` ``[B]`` (garbage if unexpanded)."""
        first = self.first_child.gather(1, node.unsqueeze(1))
        offsets = torch.arange(self.num_children, device=node.device)
        return (first + offsets).clamp(min=0)

    def is_expanded(self, node: torch.Tensor) -> torch.Tensor:
        """``[B]`` whether ``node`` ``[B]`` has children."""
        return self.first_child.gather(1, node.unsqueeze(1)).squeeze(1) != UNEXPANDED

    def count(self) -> torch.Tensor:
        """``[B, M]`` a node's N(o_i) of eq. 4: its prior count plus its real visits."""
        return self.prior_count + self.visits
