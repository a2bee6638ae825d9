"""What the planners share: the base module of the contract, the world model's state keys,
and the small helpers over roots (non-tensor values, finite rows).

:class:`RootPlannerBase` gives a planner (:class:`~vlar_torchrl.search.MCTSPlanner`, the
horizon search, CEM and MPPI) the TensorDict side of :class:`~vlar_torchrl.search.
contract.Planner`: ``forward`` flattens the roots, calls ``search`` and writes the action
and the statistics; ``acts_by`` and ``default_alpha`` default to an action blended by
eq. 1 with the paper's alpha.

Examples:
    >>> from vlar_torchrl.search.base import RootPlannerBase, strings
    >>> RootPlannerBase.acts_by, RootPlannerBase.default_alpha
    ('action', 0.6)
    >>> strings(["a", "b"], 2), strings("a", 3)
    (['a', 'b'], ['a', 'a', 'a'])
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import torch
from tensordict import NestedKey, NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import NonTensor
from torchrl.data.vla import ACTION_CHUNK_KEY, ACTION_KEY
from torchrl.envs.model_based import ModelBasedEnvBase

from . import counter_rng, phases
from .contract import search_stats
from .tree import Tree

__all__ = [
    "RepeatedValues",
    "RootPlannerBase",
    "SearchState",
    "TreePlannerBase",
    "finite_rows",
    "policy_state_keys",
    "repeat_rows",
    "roots_with_model_state",
    "strings",
    "unravel",
    "world_model_keys",
]


def roots_with_model_state(world_model: ModelBasedEnvBase, roots, state_keys) -> TensorDictBase:
    """``roots`` with every entry of the world model's state: a model whose state is not
    the env's observation (a learned model's extra outputs such as its ensemble spread,
    a latent) builds the missing ones from the observation with TorchRL's
    ``ModelBasedEnvBase.reset(tensordict)``; a ``KeyError`` names what is missing when
    it cannot."""
    keys = roots.keys(True, True)
    if all(key in keys for key in state_keys):
        return roots
    try:
        return roots.clone(False).update(world_model.reset(roots.clone(False)))
    except (KeyError, NotImplementedError) as err:
        missing = [k for k in state_keys if k not in keys]
        raise KeyError(
            f"the planner needs {missing} in the tensordict (the world model's state), "
            f"and the world model could not build them with reset(): {err}"
        ) from None


def world_model_keys(world_model: ModelBasedEnvBase) -> tuple[list, list]:
    """``(state_keys, non_tensor_keys)`` of a world model: its tensor observations and
    state entries (what a search stores per node), and its non-tensor observations (the
    instruction, passed through unchanged)."""
    spec = world_model.full_observation_spec
    is_text = {key: isinstance(spec[key], NonTensor) for key in spec.keys(True, True)}
    state_keys = [key for key, text in is_text.items() if not text] + [
        key for key in world_model.state_spec.keys(True, True) if key != "action"
    ]
    return state_keys, [key for key, text in is_text.items() if text]


class RootPlannerBase(TensorDictModuleBase):
    """What the reasoner's planners share: ``forward`` flattens the roots, calls
    ``search(roots) -> (action, stats)`` and writes ``action_key`` and ``stats_key``."""

    #: the reasoner blends the returned action into the base policy's (eq. 1)
    acts_by = "action"
    #: eq. 1's alpha for a reasoner that gives none: the paper's
    default_alpha = 0.6

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in asdict(self.config).items())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) else tensordict.unsqueeze(0)
        action, stats = self.search(flat)
        tensordict.set(self.action_key, action.reshape(*batch, *self.action_shape))
        tensordict.set(self.stats_key, stats.reshape(batch))
        return tensordict

    @staticmethod
    def _check_world_model(world_model, *, batch: bool = True, action: bool = True) -> None:
        """A ``ValueError`` unless the world model has batch size ``()`` (so it accepts
        ``[B, k]`` inputs) and, with ``action``, its action key is ``"action"``."""
        if batch and world_model.batch_size != torch.Size([]):
            raise ValueError(
                "the world model must have batch size () so it accepts [B, k] inputs, got "
                f"{tuple(world_model.batch_size)}"
            )
        if action and list(world_model.action_keys) != ["action"]:
            raise ValueError(
                f"the world model's action key must be 'action', got {world_model.action_keys}"
            )

    def _set_keys(self, proposal_key, action_key, stats_key, rng_key_key) -> None:
        """The contract's keys, and ``in_keys`` / ``out_keys`` from them and ``state_keys``."""
        self.proposal_key, self.action_key = proposal_key, action_key
        self.stats_key, self.rng_key_key = stats_key, rng_key_key
        self.in_keys = list(self.state_keys) + [proposal_key]
        self.out_keys = [action_key, stats_key]

    def _with_state(self, roots: TensorDictBase) -> TensorDictBase:
        """The roots, checked for the proposal, with every entry of the world model's state."""
        if self.proposal_key not in roots.keys(True, True):
            raise KeyError(f"the planner needs the proposal {self.proposal_key} in the tensordict")
        return roots_with_model_state(self.world_model, roots, self.state_keys)

    def _stream_keys(self, roots: TensorDictBase, batch: int, device) -> torch.Tensor:
        """``[B]`` counter-based stream keys from ``config.seed`` and the roots' ``rng_key_key``
        (key 0 for every root when absent)."""
        rng = roots.get(self.rng_key_key, None)
        rng = (
            torch.zeros(batch, dtype=torch.long, device=device)
            if rng is None
            else rng.reshape(batch).to(device=device, dtype=torch.long)
        )
        return counter_rng.stream_key(rng, self.config.seed)


@dataclass
class SearchState:
    """The state of one decision's tree search over its B roots (mctx's ``Tree`` plus the
    loop's masks): what a :class:`TreePlannerBase`'s phases read and update."""

    tree: Tree
    proposal: torch.Tensor  # [B, A] the base policy's action at the root
    rng: torch.Tensor  # [B] stream keys
    non_tensor: dict  # key -> B Python values (the instruction)
    active: torch.Tensor  # [B] still searching
    fallback: torch.Tensor  # [B] no usable result
    expansions: torch.Tensor  # [B]
    current: torch.Tensor  # [B] where the next selection starts (the root but in descent)
    all_rows: torch.Tensor  # arange(B)
    start: float  # perf_counter() at the decision's start
    task: torch.Tensor | None = None  # [B] task index of a per-task prior (MCTS)
    wm_steps: torch.Tensor | None = None  # [B] world-model steps made (horizon search)
    state_leaves: list | None = None  # the tree's state entries, as imagine() records them
    repeated: RepeatedValues | None = None
    model_time: float = 0.0
    value_time: float = 0.0

    @classmethod
    def begin(cls, tree: Tree, proposal, rng, non_tensor, active, start, **extra):
        """A search of ``proposal``'s B roots not started: no expansion, at the root."""
        batch, device = proposal.shape[0], proposal.device
        zeros = [torch.zeros(batch, dtype=torch.long, device=device) for _ in range(2)]
        return cls(
            tree=tree,
            proposal=proposal,
            rng=rng,
            non_tensor=non_tensor,
            active=active,
            fallback=~active,
            expansions=zeros[0],
            current=zeros[1],
            all_rows=torch.arange(batch, device=device),
            start=start,
            **extra,
        )


class TreePlannerBase(RootPlannerBase):
    """The loop of the tree planners (MCTS, the horizon search), as in mctx: each expansion
    is selection (eq. 5), ``_expand`` and ``_backward`` (eq. 4's backup); ``_summarize``
    makes the root's choice. Subclasses give ``exploration``, ``q_normalization`` and
    ``descent`` (selection continues from the last expanded node)."""

    descent = False

    def _out_of_time(self, start: float) -> bool:
        return False

    @torch.no_grad()
    def search(self, roots: TensorDictBase) -> tuple[torch.Tensor, TensorDict]:
        """Search from the ``[B]`` roots; returns the action (or correction) and the
        statistics. Runs without autograd: the search only evaluates its models."""
        start = time.perf_counter()
        state = self._init_search(roots, start)
        for e in range(self.config.num_expansions):
            if self._out_of_time(start) or not bool(state.active.any()):
                break
            rows, leaf_rows = self._select(state)
            if rows.numel() == 0:
                continue
            expanded = self._expand(state, rows, leaf_rows, e)
            if expanded is not None:
                self._backward(state, e, *expanded)
        return self._summarize(state)

    def _read_roots(self, roots: TensorDictBase, device):
        """``(roots, proposal [B, A] float, stream keys [B], non-tensor values)``."""
        batch = roots.batch_size[0]
        roots = self._with_state(roots)
        raw = roots.get(self.proposal_key)
        proposal = raw.reshape(batch, -1).float().to(device)
        if proposal.shape[-1] != self.action_dim:
            raise ValueError(
                f"{self.proposal_key} must have {self.action_dim} values per root "
                f"(action shape {self.action_shape}), got {tuple(raw.shape)}"
            )
        keys = roots.keys(True, True)
        # non-tensor observations (the instruction) go to the world model unchanged
        non_tensor = {
            key: strings(roots.get(key), batch) for key in self.non_tensor_keys if key in keys
        }
        return roots, proposal, self._stream_keys(roots, batch, device), non_tensor

    def _select(self, state: SearchState) -> tuple[torch.Tensor, torch.Tensor]:
        """Selection (eq. 5): ``(rows, leaf_rows)`` of the roots to expand. A simulation that
        ends on a terminal or deepest leaf backs its value up again (its visit already
        counted) and expands nothing; in descent such a root stops searching."""
        cfg, tree, all_rows = self.config, state.tree, state.all_rows
        leaf = phases.descend(
            tree, state.current, self.exploration, state.active, cfg.max_depth, self.q_normalization
        )
        expandable = (
            state.active
            & ~tree.terminal[all_rows, leaf]
            & ~tree.is_expanded(leaf)
            & (tree.depth[all_rows, leaf] < cfg.max_depth)
        )
        if self.descent:
            state.active = expandable
        else:
            stuck = state.active & ~expandable
            if bool(stuck.any()):
                phases.backup(tree, leaf[stuck], all_rows[stuck])
        rows = all_rows[expandable]
        return rows, leaf[rows]

    def _tree_stats(self, state: SearchState, chosen, fallback, device, **extra) -> TensorDict:
        """:func:`~.contract.search_stats` of the root's children, ``chosen`` -1 on fallback."""
        tree, batch = state.tree, state.all_rows.numel()
        kids = tree.children(state.current.new_zeros(batch))
        times = (time.perf_counter() - state.start, state.model_time, state.value_time)
        times = [torch.full((batch,), t, dtype=torch.float64) for t in times]
        return search_stats(
            batch,
            device,
            child_q=tree.q.gather(1, kids),
            child_count=tree.count().gather(1, kids),
            child_visits=tree.visits.gather(1, kids),
            child_value=tree.value.gather(1, kids),
            child_log_prior=tree.log_prior.gather(1, kids),
            chosen=torch.where(fallback, torch.full_like(chosen, -1), chosen),
            expansions=state.expansions,
            fallback=fallback,
            time_s=times[0],
            model_time_s=times[1],
            value_time_s=times[2],
            **extra,
        )


def policy_state_keys(policy, state_keys) -> list:
    """The entries a stateful policy keeps in the tensordict between its calls (LeRobot's
    per-env action queue ``("lerobot", ...)``): its ``out_keys`` other than its actions
    (``"action"``, TorchRL's ``("vla_action", ...)``) and the world model's
    ``state_keys``. A search carries them along each branch from the policy's own output,
    as a rollout's ``step_mdp`` carries them from one step to the next, so that a policy
    that executes chunks open loop does so in the look-ahead too.

    Example:
        >>> from tensordict.nn import TensorDictModule
        >>> policy = TensorDictModule(lambda x: (x, x), in_keys=["obs"],
        ...                           out_keys=["action", ("lerobot", "step")])
        >>> policy_state_keys(policy, ["obs"])
        [('lerobot', 'step')]
    """
    actions = {unravel(ACTION_KEY)[0], unravel(ACTION_CHUNK_KEY)[0]}  # TorchRL's VLA keys
    model = {unravel(key) for key in state_keys}
    return [
        key
        for key in getattr(policy, "out_keys", ())
        if unravel(key)[0] not in actions and unravel(key) not in model
    ]


def unravel(key: NestedKey) -> tuple:
    """A key as a tuple (``"a"`` -> ``("a",)``), to compare nested keys."""
    return (key,) if isinstance(key, str) else tuple(key)


def finite_rows(td: TensorDictBase, rows: int) -> torch.Tensor:
    """``[rows]``: whether every floating entry of the row of ``td`` is finite."""
    ok = torch.ones(rows, dtype=torch.bool, device=td.device)
    for value in td.values(True, True):
        if torch.is_tensor(value) and value.is_floating_point():
            ok &= torch.isfinite(value.reshape(rows, -1)).all(-1)
    return ok


def strings(value, batch: int) -> list:
    """The B Python values of a non-tensor entry (NonTensorData, NonTensorStack or raw)."""
    if isinstance(value, NonTensorData):
        return [value.data] * batch
    if isinstance(value, NonTensorStack):
        values = value.tolist()
    elif isinstance(value, (list, tuple)):
        values = list(value)
    else:
        return [value] * batch
    if len(values) != batch:
        raise ValueError(f"expected {batch} non-tensor values, got {len(values)}")
    return values


def repeat_rows(rows: torch.Tensor, nodes: torch.Tensor, k: int):
    """``x [B, M, ...] -> [R * k, ...]``: the state of node ``nodes[i]`` of tree ``rows[i]``,
    ``k`` times each (what ``x[rows, nodes].unsqueeze(1).expand(R, k).reshape(R * k)``
    gives, in one copy); for ``TensorDict.apply``."""
    return lambda x: x[rows, nodes].repeat_interleave(k, 0)


class RepeatedValues:
    """Each chosen root's non-tensor value ``k`` times (a ``NonTensorStack``), built once
    per decision for each key and set of rows (expansions mostly expand every root)."""

    def __init__(self, k: int):
        self.k = k
        self._cache: dict = {}

    def __call__(self, key, values: list, rows: torch.Tensor):
        index = tuple(rows.tolist())
        cached = self._cache.get((key, index))
        if cached is None:
            picked = [values[i] for i in index for _ in range(self.k)]
            cached = NonTensorStack(*[NonTensorData(v) for v in picked])
            self._cache[(key, index)] = cached
        return cached
