"""Tree search over corrections held for H steps, leaves scored after the base continues.

With one control step per edge (Algorithm 1 as written), sibling values a few steps
ahead differ by about 1e-3 on Meta-World and the search cannot tell its candidates apart
(BENCHMARKS.md). This planner keeps the paper's tree (eqs. 4 and 5 on the same
preallocated :class:`~vlar_torchrl.search.tree.Tree`, the visit-count prior of sec. 3.3)
and changes what an edge and a leaf are (docs/algorithm.md, "The horizon search"):

* **Temporal abstraction.** A child is a correction ``c`` (:mod:`.corrections`) held for
  ``horizon`` = H closed-loop steps of the base policy: the world model steps
  ``clip(pi(s_t) + c)`` H times. Depth d looks ``d x H`` steps ahead. The reasoner then
  executes the chosen correction over the next H real steps, on top of the base
  policy's own closed-loop actions (receding horizon), blended by eq. 1.
* **Leaf evaluation by continuation.** After its edge, each new child is continued for
  ``continuation`` = R steps by the base policy alone, and scored by the best value along
  that continuation (1 where the model predicts success).
* **Batched.** An expansion is one closed-loop rollout of ``H + R`` steps for all
  ``[B, k]`` new children at once (:func:`~vlar_torchrl.search.imagine.imagine`): one
  policy call and one world-model call per step.

One expansion costs ``k (H + R)`` world-model steps; a decision makes
``num_expansions`` of them and serves H executed control steps, so it costs
``num_expansions * k * (H + R) / H`` world-model steps per executed step.

Examples:
    >>> import torch
    >>> from vlar_torchrl.envs import make_env
    >>> from vlar_torchrl.policies import ScriptedExpert
    >>> from vlar_torchrl.search.horizon import HorizonConfig, HorizonPlanner
    >>> from vlar_torchrl.values import OracleRewardValue
    >>> from vlar_torchrl.world_models import SimulatorWorldModel
    >>> env = make_env("reach", render=False, return_sim_state=True)
    >>> model = SimulatorWorldModel(make_env("reach", render=False, return_sim_state=True,
    ...                                      terminate_on_success=True, steps_after_success=0))
    >>> planner = HorizonPlanner(model, OracleRewardValue(),
    ...     HorizonConfig(horizon=4, continuation=4, num_children=4),
    ...     rollout_policy=ScriptedExpert("reach"))
    >>> td = env.reset()
    >>> td["reasoner", "proposal"] = torch.zeros(4)
    >>> td = planner(td)
    >>> td["reasoner", "action"].shape, td["reasoner", "search", "child_q"].shape
    (torch.Size([4]), torch.Size([4]))
    >>> planner.world_model_steps_per_control_step
    8.0
"""

from __future__ import annotations

import math

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.model_based import ModelBasedEnvBase

from . import counter_rng, phases
from .base import (
    RepeatedValues,
    SearchState,
    TreePlannerBase,
    policy_state_keys,
    repeat_rows,
    unravel,
    world_model_keys,
)
from .bounds import action_bounds
from .config import HorizonConfig
from .contract import empty_search_stats
from .corrections import direction_corrections
from .horizon_checks import check_rollout_policy, correction_mask
from .imagine import imagine
from .tree import Tree

__all__ = ["HorizonConfig", "HorizonPlanner"]

#: eq. 5's selection in a deeper tree (``num_expansions`` > 1): c = 1/sqrt(2) on Q
#: min-max normalised, every evaluated child one prior visit
EXPLORATION = 1.0 / math.sqrt(2.0)
Q_NORMALIZATION = "minmax"
VISIT_PRIOR = "uniform"


class HorizonPlanner(TreePlannerBase):
    """The horizon search from B roots at once (see the module docstring).

    Reads the roots' world-model state, the base policy's action there under
    ``proposal_key`` ``[*B, A]`` and, when present, the correction executed since the
    previous decision under ``previous_key`` ``[*B, A]``; writes the chosen correction
    under ``action_key`` ``[*B, A]`` and the statistics under ``stats_key``: those of
    :class:`~vlar_torchrl.search.MCTSPlanner` (``child_action`` is the first corrected
    action of each root child, ``clip(proposal + c)``), plus ``child_correction``
    ``[*B, k, A]`` and ``world_model_steps`` ``[*B]``.

    The executed action is ``clip(pi(s_t) + c)`` at each of the next H steps, so the
    planner's output is a correction, not an action: :class:`~vlar_torchrl.reasoner.
    VLAReasoner` sees ``acts_by == "correction"`` and holds it over H closed-loop steps.

    Args:
        world_model: a ``ModelBasedEnvBase`` with batch size ``()`` whose action is one
            control step.
        value: writes ``value_key`` from the world model's next state.
        config: a :class:`HorizonConfig`.
        rollout_policy: the policy that acts inside the world model: the frozen base
            policy when the world model produces its inputs, or a policy distilled from
            it. A stateful one (LeRobot's action queue) keeps its state in the tree and
            along each branch (:func:`~.base.policy_state_keys`).
        action_spec: bounds of the executed action (default: the world model's).
        proposal_key, previous_key, action_key, stats_key, rng_key_key, value_key,
        instruction_key: keys (see above).
        context_keys: root entries copied into every imagined state (what names the
            episode, e.g. the layout seed a scripted policy keys its noise by).
    """

    acts_by = "correction"
    #: eq. 1's alpha for a reasoner that gives none: the corrections' norms already set
    #: how far from the base the executed action goes
    default_alpha = 0.0
    exploration, q_normalization = EXPLORATION, Q_NORMALIZATION

    def __init__(
        self,
        world_model: ModelBasedEnvBase,
        value: TensorDictModuleBase,
        config: HorizonConfig | None = None,
        *,
        rollout_policy: TensorDictModuleBase,
        action_spec=None,
        proposal_key: NestedKey = ("reasoner", "proposal"),
        previous_key: NestedKey = ("reasoner", "correction"),
        action_key: NestedKey = ("reasoner", "action"),
        stats_key: NestedKey = ("reasoner", "search"),
        rng_key_key: NestedKey = ("reasoner", "rng_key"),
        value_key: NestedKey = "state_value",
        instruction_key: NestedKey = "language_instruction",
        context_keys: tuple = ("episode_seed",),
    ):
        super().__init__()
        config = (config or HorizonConfig()).for_value(value)  # the gate its value needs
        config.validate()
        self._check_world_model(world_model, action=False)
        self.state_keys, self.non_tensor_keys = world_model_keys(world_model)
        # the instruction does not change along a branch: a world model that does not
        # predict it (a state model) gets the root's, as the rollout policy reads it
        if unravel(instruction_key) not in {unravel(k) for k in self.non_tensor_keys}:
            self.non_tensor_keys.append(instruction_key)
        check_rollout_policy(
            rollout_policy, world_model, [*self.state_keys, *self.non_tensor_keys, *context_keys]
        )
        self.world_model = world_model
        self.rollout_policy = rollout_policy
        self.value = value
        self.config = config
        self.action_shape = tuple(world_model.action_spec.shape)
        if len(self.action_shape) != 1:
            raise ValueError(
                f"the horizon search holds a correction over single control steps, but the "
                f"world model steps actions of shape {self.action_shape}: build it without "
                "chunk_size (an edge of H steps replaces the chunk)"
            )
        self.action_dim = self.action_shape[0]
        self.register_buffer("_dims", correction_mask(config, self.action_dim))
        spec = action_spec if action_spec is not None else world_model.action_spec
        low, high = action_bounds(spec)
        self.register_buffer("_low", low)
        self.register_buffer("_high", high)
        self.policy_state_keys = policy_state_keys(rollout_policy, self.state_keys)
        self.context_keys = tuple(context_keys)
        self._set_keys(proposal_key, action_key, stats_key, rng_key_key)
        self.previous_key = previous_key
        self.value_key = value_key
        self.instruction_key = instruction_key

    @property
    def horizon(self) -> int:
        """H: the control steps one decision's correction is held for."""
        return self.config.horizon

    @property
    def world_model_steps_per_control_step(self) -> float:
        """The budget: most world-model steps of a decision over the H steps it serves."""
        return self.config.world_model_steps_per_decision / self.config.horizon

    # ------------------------------------------------------------------- search
    # search (TreePlannerBase): per expansion, selection from the root (eq. 5), _expand
    # (the k corrections, one batched closed-loop rollout of H + R steps), _backward

    def _init_search(self, roots: TensorDictBase, start: float) -> SearchState:
        """The roots' tree (the previous correction at the root), streams, masks."""
        cfg = self.config
        batch = roots.batch_size[0]
        device = self._dims.device
        roots, proposal, rng, non_tensor = self._read_roots(roots, device)
        keys = roots.keys(True, True)
        previous = roots.get(self.previous_key, None)
        previous = (
            torch.zeros_like(proposal)
            if previous is None
            else previous.reshape(batch, -1).float().to(device)
        )
        k = cfg.num_children
        carried = [key for key in self.state_keys if key not in self.context_keys]
        # the context, the step counter the base may read (a learned world model does
        # not predict it: imagine() advances it along each branch from the root's) and
        # the rollout policy's own state (LeRobot's action queue)
        named = {unravel(key) for key in carried}
        extra = [
            c for c in (*self.context_keys, "step_count", *self.policy_state_keys) if c in keys
        ]
        state = roots.select(*carried, *[c for c in extra if unravel(c) not in named])
        tree = Tree.allocate(state, previous, num_children=k, num_expansions=cfg.num_expansions)
        active = torch.isfinite(proposal).all(-1) & torch.isfinite(previous).all(-1)
        return SearchState.begin(
            tree,
            proposal,
            rng,
            non_tensor,
            active,
            start,
            wm_steps=torch.zeros(batch, dtype=torch.long, device=device),
            state_leaves=list(tree.states.keys(True, True)),
            repeated=RepeatedValues(k),
        )

    def _expand(self, state: SearchState, rows, leaf_rows, e: int):
        """The k corrections of each leaf (:meth:`_candidates`), held H steps and continued
        R steps by the base in one batched rollout (:func:`~.imagine.imagine`), scored.

        Roots whose score is non-finite stop searching (fallback); returns ``(rows,
        leaf_rows, corrections, log_prior, score, terminal, recorded)`` of the others
        (``recorded``: the children's states after their edge), or ``None``.
        """
        cfg, tree = self.config, state.tree
        k = cfg.num_children
        corrections = self._candidates(tree, rows, leaf_rows, state.rng, e)
        log_prior = corrections.new_zeros(corrections.shape[:-1])  # no density: directions
        r = rows.numel()
        # every root's start state k times, in one pass over the state's entries
        starts = tree.states.apply(repeat_rows(rows, leaf_rows, k), batch_size=[r * k])
        for key, values in state.non_tensor.items():
            starts.set(key, state.repeated(key, values, rows))
        score, out = self._imagine(starts, corrections.reshape(r * k, -1), state)
        score = score.reshape(r, k)
        state.wm_steps[rows] += out.steps.reshape(r, k).sum(-1)
        terminal = out.recorded_done.reshape(r, k)  # ended within the edge
        recorded = [out.recorded.get(key) for key in state.state_leaves]
        recorded = [x.reshape(r, k, *x.shape[1:]) for x in recorded]
        ok = torch.isfinite(score).all(-1)
        if not bool(ok.all()):
            bad = rows[~ok]
            state.fallback[bad] = True
            state.active[bad] = False
            keep = ok.nonzero().squeeze(1)
            if keep.numel() == 0:
                return None
            rows, leaf_rows, corrections = rows[keep], leaf_rows[keep], corrections[keep]
            log_prior, score, terminal = log_prior[keep], score[keep], terminal[keep]
            recorded = [x[keep] for x in recorded]
        return rows, leaf_rows, corrections, log_prior, score, terminal, recorded

    def _imagine(self, starts, corrections, state):
        """The closed-loop rollout of the children, scored: 1 for a predicted success
        (``out.score``), ``w * value`` for any other; ``(score [N], out)``."""
        cfg = self.config
        out = imagine(
            self.world_model,
            self.rollout_policy,
            self.value,
            starts,
            cfg.horizon + cfg.continuation,
            correction=corrections,
            correction_steps=cfg.horizon,
            record_at=cfg.horizon,
            state_keys=state.state_leaves,
            context_keys=self.context_keys,
            value_key=self.value_key,
            policy_state_keys=tuple(self.policy_state_keys),
            low=self._low,
            high=self._high,
        )
        state.model_time += out.model_time_s
        state.value_time += out.value_time_s
        return torch.where(out.success, out.score, cfg.value_weight * out.score), out

    def _backward(
        self,
        state: SearchState,
        e: int,
        rows,
        leaf_rows,
        corrections,
        log_prior,
        score,
        terminal,
        recorded,
    ) -> None:
        """The new children (and their states) written to the tree, and the backup (eq. 4)."""
        k = self.config.num_children
        slot = 1 + e * k
        phases.write_children(
            state.tree,
            leaf_rows,
            slot,
            action=corrections,
            log_prior=log_prior,
            value=score,
            terminal=terminal,
            rows=rows,
            visit_prior=VISIT_PRIOR,
        )
        for key, x in zip(state.state_leaves, recorded):
            state.tree.states.get(key)[rows, slot : slot + k] = x
        phases.backup(state.tree, leaf_rows, rows)
        state.expansions[rows] += 1

    def _summarize(self, state: SearchState) -> tuple[torch.Tensor, TensorDict]:
        """The root's choice (child 0, the base's, unless another beats it by
        ``min_improvement``), the correction (0 on fallback) and the statistics."""
        cfg, tree, all_rows, root = self.config, state.tree, state.all_rows, state.current
        device = self._dims.device
        fallback = state.fallback | ~tree.is_expanded(root)
        kids = tree.children(root)
        q = tree.q.gather(1, kids)
        chosen = phases.root_choice(tree, "q")
        gain = q.gather(1, chosen[:, None]).squeeze(1) - q[:, 0]
        chosen = torch.where(gain > cfg.min_improvement, chosen, torch.zeros_like(chosen))
        child_correction = tree.action.gather(1, kids.unsqueeze(-1).expand(-1, -1, self.action_dim))
        best = child_correction[all_rows, chosen]
        correction = torch.where(fallback.unsqueeze(-1), torch.zeros_like(best), best)
        low, high = self._low.to(device), self._high.to(device)
        first = torch.maximum(torch.minimum(state.proposal[:, None] + child_correction, high), low)
        stats = self._tree_stats(
            state,
            chosen,
            fallback,
            device,
            child_action=first,
            child_correction=child_correction,
            world_model_steps=state.wm_steps,
        )
        return correction, stats

    def empty_stats(self, batch: int) -> TensorDict:
        """Statistics of ``batch`` roots that were not searched: the keys of :meth:`search`."""
        device = self._dims.device
        k = self.config.num_children
        stats = empty_search_stats(batch, k, self.action_shape, device)
        stats.set("child_correction", torch.zeros(batch, k, self.action_dim, device=device))
        stats.set("world_model_steps", torch.zeros(batch, dtype=torch.long, device=device))
        return stats

    # ------------------------------------------------------------------ internals
    def _candidates(self, tree, rows, leaf_rows, rng, expansion):
        """``[R, k, A]``: none, the node's own correction, then seeded directions."""
        node = tree.action[rows, leaf_rows].float()
        keys = counter_rng.stream_key(rng[rows], expansion)
        scales = tuple(float(s) for s in self.config.scales)
        return direction_corrections(
            keys, node, self.config.num_children, dims=self._dims, scales=scales, keep_previous=True
        )
