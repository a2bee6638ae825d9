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
  ``continuation`` = R steps by the base policy alone, and scored by the value along that
  continuation (its best, or its last, value; 1 where the model predicts success).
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
    >>> planner = HorizonPlanner(model, ScriptedExpert("reach"), OracleRewardValue(),
    ...     HorizonConfig(horizon=4, continuation=4, num_children=4))
    >>> td = env.reset()
    >>> td["reasoner", "proposal"] = torch.zeros(4)
    >>> td = planner(td)
    >>> td["reasoner", "action"].shape, td["reasoner", "search", "child_q"].shape
    (torch.Size([4]), torch.Size([4]))
    >>> planner.world_model_steps_per_control_step
    16.0
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.model_based import ModelBasedEnvBase

from . import counter_rng, phases
from .bounds import action_bounds
from .corrections import CORRECTION_SOURCES, direction_corrections, kde_corrections
from .imagine import LEAF_SCORES, imagine
from .planner import RootPlannerBase, _strings, empty_search_stats, world_model_keys
from .tree import Tree

__all__ = ["HorizonConfig", "HorizonPlanner"]


@dataclass
class HorizonConfig:
    """Options of :class:`HorizonPlanner`.

    Attributes:
        horizon: H, control steps per tree edge (and between two decisions).
        continuation: R, steps of the base policy alone after a new child's edge.
        num_children: k, children per expansion (child 0: no correction).
        num_expansions: expansions per decision: the first expands the root, each later
            one descends from the root by eq. 5 to a leaf (at most ``max_depth`` deep)
            and expands it.
        max_depth: levels of edges below the root.
        source: where the corrections come from, ``"directions"`` or ``"kde"`` (see
            :mod:`vlar_torchrl.search.corrections`).
        scales: norms of the corrections (in action units), cycled over the children.
        num_samples: N, prior samples drawn per expansion for ``"kde"``.
        correction_dims: indices of the action dims that get corrected (``None``: all).
        keep_previous: child 1 is the node's own correction (at the root, the one the
            previous decision executed).
        leaf_score: ``"max"`` or ``"last"`` value along edge and continuation.
        continue_with: what acts during the R continuation steps: ``"base"`` (the base
            policy alone) or ``"correction"`` (the base with the child's correction still
            held, the commitment the next decision's child 1 keeps on the table).
        exploration: c of eq. 5.
        q_normalization: ``"minmax"`` or ``"none"`` (see :class:`MCTSConfig`).
        visit_prior: ``"uniform"`` or ``"kde"`` (only with ``source="kde"``).
        min_improvement: the root child with the highest Q replaces the base policy's
            (child 0) only if its Q is higher by more than this.
        seed: seed of the search's random draws.
    """

    horizon: int = 8
    continuation: int = 24
    num_children: int = 8
    num_expansions: int = 2
    max_depth: int = 2
    source: str = "directions"
    scales: tuple[float, ...] = (0.5,)
    num_samples: int = 64
    correction_dims: tuple[int, ...] | None = (0, 1, 2)
    keep_previous: bool = True
    leaf_score: str = "max"
    continue_with: str = "base"
    exploration: float = 1.0 / math.sqrt(2.0)
    q_normalization: str = "minmax"
    visit_prior: str = "uniform"
    min_improvement: float = 0.0
    seed: int = 0

    def validate(self) -> None:
        for name in ("horizon", "num_children", "num_expansions", "max_depth", "num_samples"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if (
            isinstance(self.continuation, bool)
            or not isinstance(self.continuation, int)
            or self.continuation < 0
        ):
            raise ValueError(f"continuation must be an integer >= 0, got {self.continuation!r}")
        if self.source not in CORRECTION_SOURCES:
            raise ValueError(f"source must be one of {CORRECTION_SOURCES}, got {self.source!r}")
        scales = tuple(self.scales)
        if not scales or not all(math.isfinite(s) and s > 0 for s in scales):
            raise ValueError(f"scales must be finite numbers > 0, got {self.scales!r}")
        if self.leaf_score not in LEAF_SCORES:
            raise ValueError(f"leaf_score must be one of {LEAF_SCORES}, got {self.leaf_score!r}")
        if self.continue_with not in ("base", "correction"):
            raise ValueError(
                f'continue_with must be "base" or "correction", got {self.continue_with!r}'
            )
        phases.validate_selection(self.exploration, self.q_normalization, self.visit_prior)
        if self.visit_prior == "kde" and self.source != "kde":
            raise ValueError('visit_prior "kde" needs source "kde" (the only one with a density)')
        if not (self.min_improvement >= 0 and math.isfinite(self.min_improvement)):
            raise ValueError(f"min_improvement must be >= 0, got {self.min_improvement}")

    @property
    def world_model_steps_per_decision(self) -> int:
        """Most world-model steps of one decision: ``num_expansions * k * (H + R)``."""
        return self.num_expansions * self.num_children * (self.horizon + self.continuation)


class HorizonPlanner(RootPlannerBase):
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
        rollout_policy: the policy that acts inside the world model: the frozen base
            policy when the world model produces its inputs (a stateless policy: it is
            called on imagined states in any order), or a policy distilled from it.
        value: writes ``value_key`` from the world model's next state.
        config: a :class:`HorizonConfig`.
        prior: a :class:`~vlar_torchrl.prior.KDEPrior` over single actions, for
            ``source="kde"``.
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

    def __init__(
        self,
        world_model: ModelBasedEnvBase,
        rollout_policy: TensorDictModuleBase,
        value: TensorDictModuleBase,
        config: HorizonConfig | None = None,
        *,
        prior=None,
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
        config = config or HorizonConfig()
        config.validate()
        if world_model.batch_size != torch.Size([]):
            raise ValueError(
                "the world model must have batch size () so it accepts [B, k] inputs, got "
                f"{tuple(world_model.batch_size)}"
            )
        self.world_model = world_model
        self.rollout_policy = rollout_policy
        self.value = value
        self.prior = prior
        self.config = config
        self.action_shape = tuple(world_model.action_spec.shape)
        if len(self.action_shape) != 1:
            raise ValueError(
                f"the horizon search holds a correction over single control steps, but the "
                f"world model steps actions of shape {self.action_shape}: build it without "
                "chunk_size (an edge of H steps replaces the chunk)"
            )
        self.action_dim = self.action_shape[0]
        dims = torch.zeros(self.action_dim, dtype=torch.bool)
        chosen = (
            range(self.action_dim) if config.correction_dims is None else config.correction_dims
        )
        for d in chosen:
            if not 0 <= int(d) < self.action_dim:
                raise ValueError(
                    f"correction_dims {config.correction_dims} index an action of "
                    f"{self.action_dim} dims"
                )
            dims[int(d)] = True
        self.register_buffer("_dims", dims)
        if config.source == "kde":
            if prior is None:
                raise ValueError('source "kde" needs a prior (a KDEPrior over single actions)')
            if prior.dim != self.action_dim:
                raise ValueError(
                    f"the prior models {prior.dim}-dim actions but a tree edge holds a "
                    f"{self.action_dim}-dim correction of one control step; fit the prior on "
                    "single actions (chunk_size 1)"
                )
        spec = action_spec if action_spec is not None else world_model.action_spec
        low, high = action_bounds(spec)
        self.register_buffer("_low", low)
        self.register_buffer("_high", high)
        self.state_keys, self.non_tensor_keys = world_model_keys(world_model)
        provided = {_tuple(k) for k in self.state_keys + self.non_tensor_keys}
        provided |= {_tuple(k) for k in context_keys} | {("step_count",)}  # imagine() counts
        missing = [k for k in rollout_policy.in_keys if _tuple(k) not in provided]
        if missing:
            raise ValueError(
                f"the rollout policy reads {missing}, which the world model "
                f"({type(world_model).__name__}) does not produce: give a rollout policy that "
                "reads the world model's state (e.g. a state policy distilled from the base), "
                "or a world model that predicts those inputs (a rendering simulator)"
            )
        self.context_keys = tuple(context_keys)
        self.proposal_key = proposal_key
        self.previous_key = previous_key
        self.action_key = action_key
        self.stats_key = stats_key
        self.rng_key_key = rng_key_key
        self.value_key = value_key
        self.instruction_key = instruction_key
        self.in_keys = list(self.state_keys) + [proposal_key]
        self.out_keys = [action_key, stats_key]

    @property
    def horizon(self) -> int:
        """H: the control steps one decision's correction is held for."""
        return self.config.horizon

    @property
    def world_model_steps_per_control_step(self) -> float:
        """The budget: most world-model steps of a decision over the H steps it serves."""
        return self.config.world_model_steps_per_decision / self.config.horizon

    # ------------------------------------------------------------------- search
    @torch.no_grad()
    def search(self, roots: TensorDictBase) -> tuple[torch.Tensor, TensorDict]:
        """Search from the ``[B]`` roots; returns the correction ``[B, A]`` and the statistics."""
        cfg = self.config
        start = time.perf_counter()
        batch = roots.batch_size[0]
        device = self._dims.device
        keys = roots.keys(True, True)
        if self.proposal_key not in keys:
            raise KeyError(f"the planner needs the proposal {self.proposal_key} in the tensordict")
        missing = [key for key in self.state_keys if key not in keys]
        if missing:
            raise KeyError(
                f"the planner needs {missing} in the tensordict (the world model's state)"
            )
        proposal = roots.get(self.proposal_key).reshape(batch, -1).float().to(device)
        if proposal.shape[-1] != self.action_dim:
            raise ValueError(
                f"{self.proposal_key} must have {self.action_dim} values per root, got "
                f"{tuple(roots.get(self.proposal_key).shape)}"
            )
        previous = roots.get(self.previous_key, None)
        previous = (
            torch.zeros_like(proposal)
            if previous is None
            else previous.reshape(batch, -1).float().to(device)
        )
        k = cfg.num_children
        carried = [key for key in self.state_keys if key not in self.context_keys]
        state = roots.select(*carried, *[c for c in self.context_keys if c in keys])
        tree = Tree.allocate(state, previous, num_children=k, num_expansions=cfg.num_expansions)
        task = self._task_index(roots)
        rng = roots.get(self.rng_key_key, None)
        rng = (
            torch.zeros(batch, dtype=torch.long, device=device)
            if rng is None
            else rng.reshape(batch).to(device=device, dtype=torch.long)
        )
        rng = counter_rng.stream_key(rng, cfg.seed)
        non_tensor = {
            key: _strings(roots.get(key), batch) for key in self.non_tensor_keys if key in keys
        }
        active = torch.isfinite(proposal).all(-1) & torch.isfinite(previous).all(-1)
        fallback = ~active
        expansions = torch.zeros(batch, dtype=torch.long, device=device)
        wm_steps = torch.zeros(batch, dtype=torch.long, device=device)
        model_time = value_time = 0.0
        all_rows = torch.arange(batch, device=device)
        root = torch.zeros(batch, dtype=torch.long, device=device)
        state_leaves = list(tree.states.keys(True, True))
        repeated = _Repeated(k)
        for e in range(cfg.num_expansions):
            leaf = phases.descend(
                tree, root, cfg.exploration, active, cfg.max_depth, cfg.q_normalization
            )
            expandable = (
                active
                & ~tree.terminal[all_rows, leaf]
                & ~tree.is_expanded(leaf)
                & (tree.depth[all_rows, leaf] < cfg.max_depth)
            )
            stuck = active & ~expandable
            if bool(stuck.any()):
                phases.backup(tree, leaf[stuck], all_rows[stuck])
            rows = all_rows[expandable]
            if rows.numel() == 0:
                continue
            leaf_rows = leaf[rows]
            corrections, log_prior = self._candidates(tree, rows, leaf_rows, proposal, rng, e, task)
            r = rows.numel()
            # every root's start state k times, in one pass over the state's entries
            starts = tree.states.apply(_starts(rows, leaf_rows, k), batch_size=[r * k])
            for key, values in non_tensor.items():
                starts.set(key, repeated(key, values, rows))
            out = imagine(
                self.world_model,
                self.rollout_policy,
                self.value,
                starts,
                cfg.horizon + cfg.continuation,
                correction=corrections.reshape(r * k, -1),
                correction_steps=cfg.horizon
                + (cfg.continuation if cfg.continue_with == "correction" else 0),
                record_at=cfg.horizon,
                state_keys=state_leaves,
                context_keys=self.context_keys,
                value_key=self.value_key,
                leaf_score=cfg.leaf_score,
                low=self._low,
                high=self._high,
            )
            model_time += out.model_time_s
            value_time += out.value_time_s
            score = out.score.reshape(r, k)
            wm_steps[rows] += out.steps.reshape(r, k).sum(-1)
            terminal = out.recorded_done.reshape(r, k)
            recorded = [out.recorded.get(key) for key in state_leaves]
            recorded = [x.reshape(r, k, *x.shape[1:]) for x in recorded]
            ok = torch.isfinite(score).all(-1)
            if not bool(ok.all()):
                bad = rows[~ok]
                fallback[bad] = True
                active[bad] = False
                keep = ok.nonzero().squeeze(1)
                if keep.numel() == 0:
                    continue
                rows, leaf_rows, corrections = rows[keep], leaf_rows[keep], corrections[keep]
                log_prior, score, terminal = log_prior[keep], score[keep], terminal[keep]
                recorded = [x[keep] for x in recorded]
            slot = 1 + e * k
            phases.write_children(
                tree,
                leaf_rows,
                slot,
                action=corrections,
                log_prior=log_prior,
                value=score,
                terminal=terminal,
                rows=rows,
                visit_prior=cfg.visit_prior,
            )
            for key, x in zip(state_leaves, recorded):
                tree.states.get(key)[rows, slot : slot + k] = x
            phases.backup(tree, leaf_rows, rows)
            expansions[rows] += 1
        searched = tree.is_expanded(root)
        fallback = fallback | ~searched
        kids = tree.children(root)
        q = tree.q.gather(1, kids)
        chosen = phases.root_choice(tree, "q")
        gain = q.gather(1, chosen[:, None]).squeeze(1) - q[:, 0]
        chosen = torch.where(gain > cfg.min_improvement, chosen, torch.zeros_like(chosen))
        child_correction = tree.action.gather(1, kids.unsqueeze(-1).expand(-1, -1, self.action_dim))
        best = child_correction[all_rows, chosen]
        correction = torch.where(fallback.unsqueeze(-1), torch.zeros_like(best), best)
        low, high = self._low.to(device), self._high.to(device)
        first = torch.maximum(torch.minimum(proposal[:, None] + child_correction, high), low)
        elapsed = time.perf_counter() - start
        stats = TensorDict(
            {
                "child_action": first,
                "child_q": q,
                "child_count": tree.count().gather(1, kids),
                "child_visits": tree.visits.gather(1, kids),
                "child_value": tree.value.gather(1, kids),
                "child_log_prior": tree.log_prior.gather(1, kids),
                "chosen": torch.where(fallback, torch.full_like(chosen, -1), chosen),
                "expansions": expansions,
                "fallback": fallback,
                "time_s": torch.full((batch,), elapsed, dtype=torch.float64),
                "model_time_s": torch.full((batch,), model_time, dtype=torch.float64),
                "value_time_s": torch.full((batch,), value_time, dtype=torch.float64),
                "child_correction": child_correction,
                "world_model_steps": wm_steps,
            },
            batch_size=[batch],
            device=device,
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
    def _candidates(self, tree, rows, leaf_rows, proposal, rng, expansion, task):
        cfg = self.config
        node = tree.action[rows, leaf_rows].to(proposal.dtype)
        keys = counter_rng.stream_key(rng[rows], expansion)
        scales = tuple(float(s) for s in cfg.scales)
        keep = cfg.keep_previous
        if cfg.source == "directions":
            kids = direction_corrections(
                keys, node, cfg.num_children, dims=self._dims, scales=scales, keep_previous=keep
            )
            return kids, torch.zeros(kids.shape[:-1], dtype=kids.dtype, device=kids.device)
        return kde_corrections(
            self.prior,
            keys,
            node,
            proposal[rows],
            cfg.num_children,
            cfg.num_samples,
            dims=self._dims,
            scales=scales,
            task=None if task is None else task[rows],
            keep_previous=keep,
        )

    def _task_index(self, roots: TensorDictBase) -> torch.Tensor | None:
        if self.prior is None or getattr(self.prior, "tasks", None) is None:
            return None
        if self.instruction_key not in roots.keys(True, True):
            raise KeyError(
                f"the prior is per task, so the planner needs {self.instruction_key!r} in "
                "the tensordict"
            )
        return self.prior.task_index(_strings(roots.get(self.instruction_key), roots.shape[0]))


def _tuple(key) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)


def _starts(rows: torch.Tensor, nodes: torch.Tensor, k: int):
    """``x [B, M, ...] -> [R * k, ...]``: the state of node ``nodes[i]`` of tree ``rows[i]``,
    ``k`` times each (what ``x[rows, nodes].unsqueeze(1).expand(R, k).reshape(R * k)``
    gives, in one copy)."""
    return lambda x: x[rows, nodes].repeat_interleave(k, 0)


class _Repeated:
    """Each chosen root's non-tensor value ``k`` times (a ``NonTensorStack``), built once
    per decision for each key and set of rows (expansions mostly expand every root)."""

    def __init__(self, k: int):
        self.k = k
        self._cache: dict = {}

    def __call__(self, key, values: list, rows: torch.Tensor):
        from tensordict import NonTensorData, NonTensorStack

        index = tuple(rows.tolist())
        cached = self._cache.get((key, index))
        if cached is None:
            picked = [values[i] for i in index for _ in range(self.k)]
            cached = NonTensorStack(*[NonTensorData(v) for v in picked])
            self._cache[(key, index)] = cached
        return cached
