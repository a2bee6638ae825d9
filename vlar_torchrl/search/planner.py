"""Monte Carlo Tree Search over a world model, batched over roots and children.

Examples:
    >>> import torch
    >>> from vlar_torchrl.envs import make_env
    >>> from vlar_torchrl.prior import KDEPrior
    >>> from vlar_torchrl.search import MCTSConfig, MCTSPlanner
    >>> from vlar_torchrl.values import OracleRewardValue
    >>> from vlar_torchrl.world_models import SimulatorWorldModel
    >>> env = make_env("reach", render=False, return_sim_state=True)
    >>> world_model = SimulatorWorldModel(make_env("reach", render=False, return_sim_state=True))
    >>> prior = KDEPrior(torch.rand(500, 4) * 2 - 1)
    >>> planner = MCTSPlanner(world_model, OracleRewardValue(),
    ...                       MCTSConfig(num_samples=64, num_children=4, max_depth=2), prior=prior)
    >>> td = env.reset()
    >>> td["reasoner", "proposal"] = torch.zeros(4)
    >>> td = planner(td)
    >>> td["reasoner", "action"].shape, td["reasoner", "search", "child_q"].shape
    (torch.Size([4]), torch.Size([4]))
"""

from __future__ import annotations

import math
import time

import torch
from tensordict import NestedKey, NonTensorData, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.model_based import ModelBasedEnvBase

from . import counter_rng, phases
from .base import (
    SearchState,
    TreePlannerBase,
    finite_rows,
    strings,
    unravel,
    world_model_keys,
)
from .config import MCTSConfig
from .contract import empty_search_stats
from .tree import Tree

__all__ = ["MCTSConfig", "MCTSPlanner"]


class MCTSPlanner(TreePlannerBase):
    """MCTS (Algorithm 1, eqs. 2 to 5) from B roots at once.

    Reads the roots' world-model state (the world model's observation keys) and the base
    policy's proposal under ``proposal_key`` ``[*B, *action_shape]``; writes the search's
    action under ``action_key`` and its statistics under ``stats_key``:

    * ``child_action`` ``[*B, k, *action_shape]``, ``child_q``, ``child_count`` (prior +
      visits), ``child_visits``, ``child_value``, ``child_log_prior`` ``[*B, k]``;
    * ``chosen`` ``[*B]`` (index of the returned child), ``expansions`` ``[*B]``,
      ``fallback`` ``[*B]`` (no usable search result: the proposal is returned);
    * ``time_s``, ``model_time_s``, ``value_time_s`` ``[*B]`` (the whole decision, and
      the parts spent in the world model and in the value; the same for every root);
    * when the world model's state holds the frame ``image_key`` (a rendering
      :class:`~vlar_torchrl.world_models.SimulatorWorldModel`) and
      ``config.record_images`` is not ``"none"``: ``chosen_image`` uint8 ``[*B, C, H, W]``,
      the imagined frame of the returned root child (zeros on fallback), and for
      ``"children"`` ``child_image`` uint8 ``[*B, k, C, H, W]`` (zeros for a root that was
      never expanded). They are gathered from the tree's node states, no extra model call.

    Each expansion is one batched call of the prior's Top-k (eq. 2), one world-model
    ``step`` over all ``[R, k]`` children of the R roots being expanded (eq. 3), one value
    call, and the batched backup (eq. 4) and selection (eq. 5).

    Randomness is counter-based: root b draws its candidates from a stream keyed by
    ``(seed, rng_key[b], expansion)``, so a root gets the same search whatever batch it is
    in. ``rng_key_key`` ``[*B]`` int64 is read when present (the reasoner writes one per
    decision); otherwise every root uses key 0.

    Roots whose world model or value output is non-finite stop searching and fall back to
    the proposal. The planner knows nothing of the environment: it drives any
    ``ModelBasedEnvBase`` with batch size ``()`` and any value module that reads the
    world model's observation keys and writes ``value_key``.

    TorchRL's ``MPCPlannerBase`` (CEM, MPPI) plans from scratch and writes only an
    action; this planner starts from a proposal and writes its tree's statistics, so it is
    a plain ``TensorDictModuleBase`` with the same ``env``-in, action-out contract.

    Args:
        world_model: a ``ModelBasedEnvBase`` with batch size ``()``.
        value: a TensorDict module writing ``value_key`` ``[..., 1]`` from the world
            model's next observation.
        config: a :class:`MCTSConfig`.
        prior: the children's proposal (eq. 2): a :class:`~vlar_torchrl.prior.KDEPrior`
            whose dim is the flattened action, or a Gaussian proposal.
        proposal_key, action_key, stats_key, rng_key_key, value_key: keys (see above).
        instruction_key: read for a per-task prior.
        image_key: the imagined camera frame in the world model's state.
    """

    def __init__(
        self,
        world_model: ModelBasedEnvBase,
        value: TensorDictModuleBase,
        config: MCTSConfig | None = None,
        *,
        prior,
        proposal_key: NestedKey = ("reasoner", "proposal"),
        action_key: NestedKey = ("reasoner", "action"),
        stats_key: NestedKey = ("reasoner", "search"),
        rng_key_key: NestedKey = ("reasoner", "rng_key"),
        value_key: NestedKey = "state_value",
        instruction_key: NestedKey = "language_instruction",
        image_key: NestedKey = ("observation", "image"),
    ):
        super().__init__()
        config = config or MCTSConfig()
        config.validate()
        self._check_world_model(world_model)
        self.world_model = world_model
        self.prior = prior
        self.value = value
        self.config = config
        self.action_shape = tuple(world_model.action_spec.shape)
        self.action_dim = math.prod(self.action_shape)
        if prior.dim != self.action_dim:
            raise ValueError(
                f"the prior models {prior.dim}-dim actions but the world model's action has "
                f"shape {self.action_shape} ({self.action_dim} values); fit the prior with "
                "chunk_size matching the world model's chunk"
            )
        spec = world_model.full_observation_spec
        self.state_keys, self.non_tensor_keys = world_model_keys(world_model)
        self._set_keys(proposal_key, action_key, stats_key, rng_key_key)
        self.value_key = value_key
        self.instruction_key = instruction_key
        self.image_key = image_key
        # the frame's [C, H, W] when imagined frames are recorded, else None
        self.image_shape = None
        if config.record_images != "none" and unravel(image_key) in [
            unravel(key) for key in self.state_keys
        ]:
            self.image_shape = tuple(spec[image_key].shape)

    # ------------------------------------------------------------------- search
    # search (TreePlannerBase), as in mctx: per expansion, selection down to a leaf
    # (eq. 5), _expand (the prior's Top-k, one world-model step, the value: eqs. 2 and 3)
    # and _backward (the children written, eq. 4's backup)

    @property
    def exploration(self) -> float:
        return self.config.exploration

    @property
    def q_normalization(self) -> str:
        return self.config.q_normalization

    @property
    def descent(self) -> bool:
        """Descent continues from the last expanded node; the standard form restarts at
        the root."""
        return self.config.mode == "descent"

    def _out_of_time(self, start: float) -> bool:
        budget = self.config.time_budget_s
        return budget is not None and time.perf_counter() - start >= budget

    def _init_search(self, roots: TensorDictBase, start: float) -> SearchState:
        """The roots' tree (the proposal at the root), task, random streams and masks."""
        cfg = self.config
        device = self.world_model.device
        roots, proposal, rng, non_tensor = self._read_roots(roots, device)
        tree = Tree.allocate(
            roots.select(*self.state_keys).to(device),
            proposal,
            num_children=cfg.num_children,
            num_expansions=cfg.num_expansions,
        )
        active = torch.isfinite(proposal).all(-1)
        task = self._task_index(roots)
        return SearchState.begin(tree, proposal, rng, non_tensor, active, start, task=task)

    def _expand(self, state: SearchState, rows, leaf_rows, e: int):
        """Expansion (eq. 2: N candidates from the prior, the k nearest the node's action),
        simulation (eq. 3: one world-model step for all R x k children) and evaluation.

        Roots whose model or value output is non-finite stop searching (fallback);
        returns ``(rows, leaf_rows, children, log_prior, value, next_states)`` of the
        others, or ``None`` when none is left.
        """
        cfg, tree = self.config, state.tree
        k = cfg.num_children
        keys = counter_rng.stream_key(state.rng[rows], e)
        uniform = counter_rng.uniform(keys, (cfg.num_samples,))
        normal = counter_rng.normal(
            counter_rng.stream_key(keys, 1), (cfg.num_samples, self.action_dim)
        )
        children, log_prior = self.prior.expand(
            tree.action[rows, leaf_rows],
            cfg.num_samples,
            k,
            task=None if state.task is None else state.task[rows],
            noise=(uniform, normal),
            include_anchor=cfg.include_proposal and e == 0,
        )
        inputs = tree.states[rows, leaf_rows].unsqueeze(1).expand(rows.numel(), k).clone()
        inputs.set("action", children.reshape(rows.numel(), k, *self.action_shape))
        for key, values in state.non_tensor.items():
            picked = [values[i] for i in rows.tolist()]
            inputs.set(key, torch.stack([NonTensorData(v, batch_size=[k]) for v in picked]))
        t0 = time.perf_counter()
        nxt = self.world_model.step(inputs).get("next")
        t1 = time.perf_counter()
        nxt = self.value(nxt)
        t2 = time.perf_counter()
        state.model_time += t1 - t0
        state.value_time += t2 - t1
        value = nxt.get(self.value_key).reshape(rows.numel(), k)
        ok = torch.isfinite(value).all(-1) & finite_rows(nxt.select(*self.state_keys), rows.numel())
        if not bool(ok.all()):
            bad = rows[~ok]
            state.fallback[bad] = True
            state.active[bad] = False
            rows, leaf_rows = rows[ok], leaf_rows[ok]
            children, log_prior, value = children[ok], log_prior[ok], value[ok]
            nxt = nxt[ok]
            if rows.numel() == 0:
                return None
        return rows, leaf_rows, children, log_prior, value, nxt

    def _backward(
        self, state: SearchState, e: int, rows, leaf_rows, children, log_prior, value, nxt
    ) -> None:
        """The new children written to the tree, and backpropagation (eq. 4)."""
        k = self.config.num_children
        phases.write_children(
            state.tree,
            leaf_rows,
            1 + e * k,
            action=children,
            log_prior=log_prior,
            value=value,
            terminal=nxt.get("done").reshape(rows.numel(), k),
            states=nxt.select(*self.state_keys),
            rows=rows,
            visit_prior=self.config.visit_prior,
        )
        phases.backup(state.tree, leaf_rows, rows)
        state.expansions[rows] += 1
        if self.config.mode == "descent":
            state.current[rows] = leaf_rows

    def _summarize(self, state: SearchState) -> tuple[torch.Tensor, TensorDict]:
        """The root's choice, the returned action (the proposal on fallback) and the
        :class:`~vlar_torchrl.search.contract.SearchStats`."""
        cfg, tree, all_rows = self.config, state.tree, state.all_rows
        batch, k, device = all_rows.numel(), cfg.num_children, self.world_model.device
        searched = tree.is_expanded(torch.zeros(batch, dtype=torch.long, device=device))
        fallback = state.fallback | ~searched
        chosen = phases.root_choice(tree, cfg.root_selection)
        kids = tree.children(torch.zeros(batch, dtype=torch.long, device=device))
        best = tree.action[all_rows, kids[all_rows, chosen]]
        action = torch.where(fallback.unsqueeze(-1), state.proposal, best)
        child_action = tree.action.gather(1, kids.unsqueeze(-1).expand(-1, -1, self.action_dim))
        stats = self._tree_stats(
            state,
            chosen,
            fallback,
            device,
            child_action=child_action.reshape(batch, k, *self.action_shape),
        )
        if self.image_shape is not None:
            frames = tree.states.get(self.image_key)  # [B, M, C, H, W]
            chosen_image = frames[all_rows, kids[all_rows, chosen]].to(torch.uint8)
            blank = fallback.reshape(batch, 1, 1, 1)
            stats.set("chosen_image", chosen_image.masked_fill(blank, 0))
            if cfg.record_images == "children":
                child_image = frames[all_rows.unsqueeze(1), kids].to(torch.uint8)
                blank = ~searched.reshape(batch, 1, 1, 1, 1)
                stats.set("child_image", child_image.masked_fill(blank, 0))
        return action.reshape(batch, *self.action_shape), stats

    def empty_stats(self, batch: int) -> TensorDict:
        """Statistics of ``batch`` roots that were not searched (``chosen`` -1, zeros).

        The same keys and shapes as :meth:`search` writes (the frames included), so the
        statistics of searched and unsearched steps stack in a rollout.
        """
        k = self.config.num_children
        device = self.world_model.device
        stats = empty_search_stats(batch, k, self.action_shape, device)
        if self.image_shape is not None:
            frame = (batch, *self.image_shape)
            stats.set("chosen_image", torch.zeros(frame, dtype=torch.uint8, device=device))
            if self.config.record_images == "children":
                frames = (batch, k, *self.image_shape)
                stats.set("child_image", torch.zeros(frames, dtype=torch.uint8, device=device))
        return stats

    def _task_index(self, roots: TensorDictBase) -> torch.Tensor | None:
        if getattr(self.prior, "tasks", None) is None:
            return None
        if self.instruction_key not in roots.keys(True, True):
            raise KeyError(
                f"the prior is per task, so the planner needs {self.instruction_key!r} in "
                "the tensordict"
            )
        return self.prior.task_index(strings(roots.get(self.instruction_key), roots.shape[0]))
