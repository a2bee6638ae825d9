"""The phases of the search (Algorithm 1) as small batched functions over a :class:`Tree`.

Every function works on all B trees at once; loops run over tree depth only, never over
roots or children.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from vlar_torchrl.search.tree import Tree
    >>> from vlar_torchrl.search import phases
    >>> tree = Tree.allocate(TensorDict({}, batch_size=[1]), torch.zeros(1, 1), 2, 1)
    >>> leaf = torch.zeros(1, dtype=torch.long)
    >>> phases.write_children(tree, leaf, slot=1, action=torch.ones(1, 2, 1),
    ...     log_prior=torch.zeros(1, 2), value=torch.tensor([[0.2, 0.8]]),
    ...     terminal=torch.zeros(1, 2, dtype=torch.bool))
    >>> phases.backup(tree, leaf)
    >>> tree.q[0, :3].tolist()  # the root's Q: eq. 4 with prior counts 1 and 1
    [0.5, 0.20000000298023224, 0.800000011920929]
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from .tree import UNEXPANDED, Tree

__all__ = [
    "Q_NORMALIZATIONS",
    "VISIT_PRIORS",
    "backup",
    "descend",
    "normalized_q",
    "prior_counts",
    "root_choice",
    "select_child",
    "validate_selection",
    "ucb_scores",
    "write_children",
]

VISIT_PRIORS = ("kde", "uniform")
ROOT_RULES = ("q", "visits")
Q_NORMALIZATIONS = ("none", "minmax")


def validate_selection(exploration: float, q_normalization: str, visit_prior: str) -> None:
    """The checks every tree search's options share: eq. 5's ``c``, the Q normalisation
    and the visit-count prior; a ``ValueError`` naming the option."""
    if not (exploration >= 0 and math.isfinite(exploration)):
        raise ValueError(f"exploration must be a finite number >= 0, got {exploration}")
    if q_normalization not in Q_NORMALIZATIONS:
        raise ValueError(
            f"q_normalization must be one of {Q_NORMALIZATIONS}, got {q_normalization!r}"
        )
    if visit_prior not in VISIT_PRIORS:
        raise ValueError(f"visit_prior must be one of {VISIT_PRIORS}, got {visit_prior!r}")


def prior_counts(log_prior: torch.Tensor, visit_prior: str = "kde") -> torch.Tensor:
    """The visit-count prior of k siblings ``[..., k]`` (sec. 3.3: N(a) proportional to p(a)).

    ``"kde"``: ``k * p(a) / sum of p over the siblings``, so siblings' prior counts sum to
    k; ``"uniform"``: 1 each (every evaluated child counts as one visit, plain MCTS).
    """
    k = log_prior.shape[-1]
    if visit_prior == "kde":
        return k * torch.softmax(log_prior, dim=-1)
    if visit_prior == "uniform":
        return torch.ones_like(log_prior)
    raise ValueError(f"visit_prior must be one of {VISIT_PRIORS}, got {visit_prior!r}")


def normalized_q(tree: Tree, q: torch.Tensor) -> torch.Tensor:
    """``q`` ``[B, ...]`` rescaled to ``[0, 1]`` by the min and max Q of each tree's nodes.

    MuZero's min-max normalisation: eq. 5 adds an exploration bonus of order ``c`` to Q,
    so when values differ by 1e-3 (a shaped reward a few steps ahead) the bonus alone
    decides. Normalising makes ``c`` relative to the spread of values found so far. Where
    all values are equal the normalised Q is 0 and exploration decides.
    """
    used = tree.parent != UNEXPANDED
    used[:, 0] = True
    inf = torch.full_like(tree.q, torch.inf)
    low = torch.where(used, tree.q, inf).amin(1)
    high = torch.where(used, tree.q, -inf).amax(1)
    shape = (-1,) + (1,) * (q.dim() - 1)
    span = (high - low).reshape(shape)
    scaled = (q - low.reshape(shape)) / span.clamp(min=1e-12)
    return torch.where(span > 1e-12, scaled, torch.zeros_like(q))


def ucb_scores(
    tree: Tree, node: torch.Tensor, exploration: float, q_normalization: str = "none"
) -> torch.Tensor:
    """Eq. 5 for the children of ``node`` ``[B]``: ``Q + c * sqrt(ln N(parent) / (1 + N))``.

    ``N(parent)`` is the sum of the children's counts (eq. 4, first line). TorchRL's
    ``UCBScore`` computes ``c * sqrt(N) / (1 + n)`` (no logarithm) and returns NaN for
    unvisited children, so it is not eq. 5; this is the paper's formula.
    ``q_normalization="minmax"`` uses :func:`normalized_q` in place of Q.
    """
    kids = tree.children(node)
    count = tree.count().gather(1, kids)
    q = tree.q.gather(1, kids)
    if q_normalization == "minmax":
        q = normalized_q(tree, q)
    elif q_normalization != "none":
        raise ValueError(
            f"q_normalization must be one of {Q_NORMALIZATIONS}, got {q_normalization!r}"
        )
    parent_count = count.sum(-1, keepdim=True).clamp(min=1.0)
    return q + exploration * torch.sqrt(torch.log(parent_count) / (1.0 + count))


def select_child(
    tree: Tree, node: torch.Tensor, exploration: float, q_normalization: str = "none"
) -> torch.Tensor:
    """Eq. 5: ``[B]`` node index of the child of ``node`` with the highest UCB score."""
    best = ucb_scores(tree, node, exploration, q_normalization).argmax(-1, keepdim=True)
    return tree.children(node).gather(1, best).squeeze(1)


def descend(
    tree: Tree,
    start: torch.Tensor,
    exploration: float,
    active: torch.Tensor,
    max_depth: int,
    q_normalization: str = "none",
) -> torch.Tensor:
    """Selection: from ``start`` ``[B]``, follow eq. 5 while the node has children.

    Stops at an unexpanded node, a terminal node, or a node at ``max_depth``; each
    selected child gets one real visit. Roots where ``active`` is False stay at
    ``start``. Returns the ``[B]`` leaves.
    """
    node = start.clone()
    rows = torch.arange(tree.batch_size, device=node.device)
    for _ in range(max_depth + 1):
        go = (
            active
            & tree.is_expanded(node)
            & ~tree.terminal[rows, node]
            & (tree.depth[rows, node] < max_depth)
        )
        if not bool(go.any()):
            break
        child = select_child(tree, node, exploration, q_normalization)
        node = torch.where(go, child, node)
        tree.visits[rows[go], node[go]] += 1.0
    return node


def write_children(
    tree: Tree,
    leaf: torch.Tensor,
    slot: int,
    action: torch.Tensor,
    log_prior: torch.Tensor,
    value: torch.Tensor,
    terminal: torch.Tensor,
    states: TensorDictBase | None = None,
    rows: torch.Tensor | None = None,
    visit_prior: str = "kde",
) -> None:
    """Expansion and evaluation: record the k children of ``leaf`` in slots ``slot..slot+k``.

    ``rows`` ``[R]`` selects the trees being expanded (all by default); ``leaf`` ``[R]``,
    ``action`` ``[R, k, D]``, ``log_prior``, ``value``, ``terminal`` ``[R, k]`` and
    ``states`` ``[R, k]`` are given for those rows. A new child has no children, so its
    Q is its value (docs/algorithm.md, "Open choices and their defaults": eq. 4 without
    children).
    """
    k = tree.num_children
    if rows is None:
        rows = torch.arange(tree.batch_size, device=leaf.device)
    block = slice(slot, slot + k)
    tree.action[rows, block] = action.to(tree.action.dtype)
    tree.log_prior[rows, block] = log_prior.to(tree.log_prior.dtype)
    tree.prior_count[rows, block] = prior_counts(log_prior, visit_prior).to(tree.q.dtype)
    tree.value[rows, block] = value.to(tree.q.dtype)
    tree.q[rows, block] = value.to(tree.q.dtype)
    tree.terminal[rows, block] = terminal
    tree.parent[rows, block] = leaf.unsqueeze(1)
    tree.depth[rows, block] = tree.depth[rows, leaf].unsqueeze(1) + 1
    tree.first_child[rows, leaf] = slot
    if states is not None:
        tree.states[rows, block] = states


def backup(tree: Tree, leaf: torch.Tensor, rows: torch.Tensor | None = None) -> None:
    """Backpropagation, eq. 4, from ``leaf`` ``[R]`` up to the root, bottom-up.

    Every expanded node on the path gets
    ``Q(o_i) = (N(o_i) v_i + sum_j N(o_j) Q(o_j)) / (N(o_i) + sum_j N(o_j))`` over its
    children j, with ``N`` the prior count plus the real visits. The root has no value
    estimate of its own (the world model never predicted its state), so its own weight is
    0 and its Q is the count-weighted mean of its children.
    """
    if rows is None:
        rows = torch.arange(tree.batch_size, device=leaf.device)
    node = leaf.clone()
    alive = torch.ones_like(node, dtype=torch.bool)
    offsets = torch.arange(tree.num_children, device=node.device)
    count = tree.count()
    while bool(alive.any()):
        r, n = rows[alive], node[alive]
        first = tree.first_child[r, n]
        expanded = first != UNEXPANDED
        r, n, first = r[expanded], n[expanded], first[expanded]
        kids = first.unsqueeze(1) + offsets
        kid_count = count[r.unsqueeze(1), kids]
        kid_q = tree.q[r.unsqueeze(1), kids]
        own = torch.where(n == 0, torch.zeros_like(n, dtype=count.dtype), count[r, n])
        total = own * tree.value[r, n] + (kid_count * kid_q).sum(-1)
        tree.q[r, n] = total / (own + kid_count.sum(-1))
        parent = tree.parent[rows, node]
        alive = alive & (parent != UNEXPANDED)
        node = torch.where(alive, parent, node)


def root_choice(tree: Tree, rule: str = "q") -> torch.Tensor:
    """Index ``[B]`` (0..k-1) of the root child whose action the reasoner returns.

    ``"q"``: highest Q (Algorithm 1); ``"visits"``: highest count N, ties broken by Q.
    """
    root = torch.zeros(tree.batch_size, dtype=torch.long, device=tree.q.device)
    kids = tree.children(root)
    q = tree.q.gather(1, kids)
    if rule == "q":
        return q.argmax(-1)
    if rule == "visits":
        count = tree.count().gather(1, kids)
        best = count == count.max(-1, keepdim=True).values
        return torch.where(best, q, torch.full_like(q, -torch.inf)).argmax(-1)
    raise ValueError(f"root_selection must be one of {ROOT_RULES}, got {rule!r}")
