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
    >>> planner = MCTSPlanner(world_model, prior, OracleRewardValue(),
    ...                       MCTSConfig(num_samples=64, num_children=4, max_depth=2))
    >>> td = env.reset()
    >>> td["reasoner", "proposal"] = torch.zeros(4)
    >>> td = planner(td)
    >>> td["reasoner", "action"].shape, td["reasoner", "search", "child_q"].shape
    (torch.Size([4]), torch.Size([4]))
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import torch
from tensordict import NestedKey, NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import NonTensor
from torchrl.envs.model_based import ModelBasedEnvBase

from . import counter_rng, phases
from .tree import Tree

__all__ = ["MCTSConfig", "MCTSPlanner", "RECORD_IMAGES", "SEARCH_MODES"]

SEARCH_MODES = ("descent", "standard")
RECORD_IMAGES = ("none", "chosen", "children")


@dataclass
class MCTSConfig:
    """Options of :class:`MCTSPlanner` (the `paper` preset); the defaults are docs/algorithm.md's.

    Attributes:
        num_samples: N, candidates drawn from the prior per expansion (eq. 2).
        num_children: k, children kept per expansion (Top-k nearest the node's action).
        max_depth: MaxDepth: levels of expansion below the root.
        mode: ``"descent"`` is Algorithm 1 as written: one path, each depth expanding the
            child selected at the previous one (``k * max_depth`` world-model steps).
            ``"standard"`` runs ``num_simulations`` simulations, each descending from the
            root by eq. 5 to a leaf (at most ``max_depth`` deep) and expanding it.
        num_simulations: S, for ``"standard"`` (``None``: ``max_depth``, the same number
            of world-model steps as ``"descent"``).
        exploration: c of eq. 5.
        q_normalization: ``"minmax"`` (Q rescaled by the min and max Q of the tree before
            eq. 5, as MuZero does, so ``c`` is relative to the spread of the values rather
            than to their absolute scale) or ``"none"`` (eq. 5 as written, the paper's).
            The one default that differs from the paper (docs/algorithm.md): with a
            shaped-reward value a few steps ahead, sibling Q values differ by about
            1e-3, so eq. 5's bonus (of order c = 0.71) alone picks the path, by prior
            count; on mw-dev with the simulator and the oracle value, 160 paired
            episodes, the drifting expert
            succeeded 50.6%, the reasoner 54.4% with ``"none"`` and 56.9% with
            ``"minmax"``.
        visit_prior: ``"kde"`` (sec. 3.3: a child's prior count is ``k p(a) / sum p``
            over its siblings) or ``"uniform"`` (1 per evaluated child).
        include_proposal: the base policy's proposal is always one of the root's k
            children (the search can only add options to the VLA's, never remove it).
        root_selection: ``"q"`` (highest Q, Algorithm 1) or ``"visits"``.
        time_budget_s: wall-clock budget per decision; the search stops expanding when it
            is spent and returns the best action found so far (``None``: no budget).
        seed: seed of the search's random draws.
        record_images: which imagined frames go into the statistics when the world model's
            state holds an image (the planner's ``image_key``): ``"chosen"`` the frame of
            the returned root child (``chosen_image``), ``"children"`` also those of all
            root children (``child_image``), ``"none"`` no frames.
    """

    num_samples: int = 256
    num_children: int = 8
    max_depth: int = 3
    mode: str = "descent"
    num_simulations: int | None = None
    exploration: float = 1.0 / math.sqrt(2.0)
    q_normalization: str = "minmax"
    visit_prior: str = "kde"
    include_proposal: bool = True
    root_selection: str = "q"
    time_budget_s: float | None = None
    seed: int = 0
    record_images: str = "chosen"

    def validate(self) -> None:
        if self.mode not in SEARCH_MODES:
            raise ValueError(f"mode must be one of {SEARCH_MODES}, got {self.mode!r}")
        for name in ("num_samples", "num_children", "max_depth"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_children > self.num_samples:
            raise ValueError(
                f"num_children={self.num_children} > num_samples={self.num_samples}: "
                "Top-k keeps k of the N drawn candidates, so k must be at most N"
            )
        if self.num_simulations is not None and self.num_simulations < 1:
            raise ValueError(f"num_simulations must be >= 1, got {self.num_simulations}")
        phases.validate_selection(self.exploration, self.q_normalization, self.visit_prior)
        if self.root_selection not in phases.ROOT_RULES:
            raise ValueError(
                f"root_selection must be one of {phases.ROOT_RULES}, got {self.root_selection!r}"
            )
        if self.time_budget_s is not None and not self.time_budget_s >= 0:
            raise ValueError(f"time_budget_s must be >= 0 or None, got {self.time_budget_s}")
        if self.record_images not in RECORD_IMAGES:
            raise ValueError(
                f"record_images must be one of {RECORD_IMAGES}, got {self.record_images!r}"
            )

    @property
    def num_expansions(self) -> int:
        if self.mode == "descent":
            return self.max_depth
        return self.num_simulations if self.num_simulations is not None else self.max_depth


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


def empty_search_stats(batch: int, num_children: int, action_shape, device) -> TensorDict:
    """The statistics of ``batch`` roots that were not searched (``chosen`` -1, zeros),
    with ``num_children`` root children: the keys every planner writes, so searched and
    unsearched steps stack in a rollout."""
    zeros = torch.zeros(batch, num_children, device=device)
    return TensorDict(
        {
            "child_action": torch.zeros(batch, num_children, *action_shape, device=device),
            "child_q": zeros,
            "child_count": zeros.clone(),
            "child_visits": zeros.clone(),
            "child_value": zeros.clone(),
            "child_log_prior": zeros.clone(),
            "chosen": torch.full((batch,), -1, dtype=torch.long, device=device),
            "expansions": torch.zeros(batch, dtype=torch.long, device=device),
            "fallback": torch.zeros(batch, dtype=torch.bool, device=device),
            "time_s": torch.zeros(batch, dtype=torch.float64, device=device),
            "model_time_s": torch.zeros(batch, dtype=torch.float64, device=device),
            "value_time_s": torch.zeros(batch, dtype=torch.float64, device=device),
        },
        batch_size=[batch],
        device=device,
    )


class RootPlannerBase(TensorDictModuleBase):
    """What the reasoner's planners share: ``forward`` flattens the roots, calls
    ``search(roots) -> (action, stats)`` and writes ``action_key`` and ``stats_key``."""

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in asdict(self.config).items())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) else tensordict.unsqueeze(0)
        action, stats = self.search(flat)
        tensordict.set(self.action_key, action.reshape(*batch, *self.action_shape))
        tensordict.set(self.stats_key, stats.reshape(batch))
        return tensordict


class MCTSPlanner(RootPlannerBase):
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
    * when the world model's state holds the frame ``image_key`` (an
      :class:`~vlar_torchrl.world_models.ImageWorldModel`, a rendering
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
        prior: a :class:`~vlar_torchrl.prior.KDEPrior` whose dim is the flattened action.
        value: a TensorDict module writing ``value_key`` ``[..., 1]`` from the world
            model's next observation.
        config: a :class:`MCTSConfig`.
        proposal_key, action_key, stats_key, rng_key_key, value_key: keys (see above).
        instruction_key: read for a per-task prior.
        image_key: the imagined camera frame in the world model's state.
    """

    def __init__(
        self,
        world_model: ModelBasedEnvBase,
        prior,
        value: TensorDictModuleBase,
        config: MCTSConfig | None = None,
        *,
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
        if world_model.batch_size != torch.Size([]):
            raise ValueError(
                "the world model must have batch size () so it accepts [B, k] inputs, got "
                f"{tuple(world_model.batch_size)}"
            )
        if list(world_model.action_keys) != ["action"]:
            raise ValueError(
                f"the world model's action key must be 'action', got {world_model.action_keys}"
            )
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
        self.proposal_key = proposal_key
        self.action_key = action_key
        self.stats_key = stats_key
        self.rng_key_key = rng_key_key
        self.value_key = value_key
        self.instruction_key = instruction_key
        self.image_key = image_key
        # the frame's [C, H, W] when imagined frames are recorded, else None
        self.image_shape = None
        if config.record_images != "none" and _unravel(image_key) in [
            _unravel(key) for key in self.state_keys
        ]:
            self.image_shape = tuple(spec[image_key].shape)
        self.in_keys = list(self.state_keys) + [proposal_key]
        self.out_keys = [action_key, stats_key]

    # ------------------------------------------------------------------- search
    @torch.no_grad()
    def search(self, roots: TensorDictBase) -> tuple[torch.Tensor, TensorDict]:
        """Search from the ``[B]`` roots of ``roots``; returns the action and the statistics.

        Runs without autograd: the search only evaluates its models.
        """
        cfg = self.config
        start = time.perf_counter()
        model_time = value_time = 0.0
        batch = roots.batch_size[0]
        device = self.world_model.device
        if self.proposal_key not in roots.keys(True, True):
            raise KeyError(f"the planner needs the proposal {self.proposal_key} in the tensordict")
        if any(key not in roots.keys(True, True) for key in self.state_keys):
            # a model whose state is not the env's observation (a learned model's extra
            # outputs, a latent) builds its root state from the observation: TorchRL's
            # ModelBasedEnvBase.reset(tensordict)
            try:
                roots = roots.clone(False).update(self.world_model.reset(roots.clone(False)))
            except (KeyError, NotImplementedError) as err:
                missing = [k for k in self.state_keys if k not in roots.keys(True, True)]
                raise KeyError(
                    f"the planner needs {missing} in the tensordict (the world model's state), "
                    f"and the world model could not build them with reset(): {err}"
                )
        proposal = roots.get(self.proposal_key).to(device)
        proposal = proposal.reshape(batch, -1).float()
        if proposal.shape[-1] != self.action_dim:
            raise ValueError(
                f"{self.proposal_key} must have {self.action_dim} values per root "
                f"(action shape {self.action_shape}), got "
                f"{tuple(roots.get(self.proposal_key).shape)}"
            )
        k = cfg.num_children
        tree = Tree.allocate(
            roots.select(*self.state_keys).to(device),
            proposal,
            num_children=k,
            num_expansions=cfg.num_expansions,
        )
        task = self._task_index(roots)
        rng = roots.get(self.rng_key_key, None)
        rng = (
            torch.zeros(batch, dtype=torch.long, device=device)
            if rng is None
            else rng.reshape(batch).to(device=device, dtype=torch.long)
        )
        rng = counter_rng.stream_key(rng, cfg.seed)
        # non-tensor observations (the instruction) go to the world model unchanged
        non_tensor = {
            key: _strings(roots.get(key), batch)
            for key in self.non_tensor_keys
            if key in roots.keys(True, True)
        }

        active = torch.isfinite(proposal).all(-1)
        fallback = ~active
        expansions = torch.zeros(batch, dtype=torch.long, device=device)
        current = torch.zeros(batch, dtype=torch.long, device=device)
        all_rows = torch.arange(batch, device=device)
        for e in range(cfg.num_expansions):
            if cfg.time_budget_s is not None and time.perf_counter() - start >= cfg.time_budget_s:
                break
            if not bool(active.any()):
                break
            # Selection (eq. 5): descent continues from the last expanded node, the
            # standard form restarts at the root.
            leaf = phases.descend(
                tree, current, cfg.exploration, active, cfg.max_depth, cfg.q_normalization
            )
            expandable = (
                active
                & ~tree.terminal[all_rows, leaf]
                & ~tree.is_expanded(leaf)
                & (tree.depth[all_rows, leaf] < cfg.max_depth)
            )
            if cfg.mode == "descent":
                active = expandable
            else:
                # a simulation that ends on a terminal or deepest leaf backs its value up
                # again (its visit already counted) and expands nothing
                stuck = active & ~expandable
                if bool(stuck.any()):
                    phases.backup(tree, leaf[stuck], all_rows[stuck])
            rows = all_rows[expandable]
            if rows.numel() == 0:
                continue
            leaf_rows = leaf[rows]
            # Expansion (eq. 2): N candidates from the prior, the k nearest the node's action
            keys = counter_rng.stream_key(rng[rows], e)
            uniform = counter_rng.uniform(keys, (cfg.num_samples,))
            normal = counter_rng.normal(
                counter_rng.stream_key(keys, 1), (cfg.num_samples, self.action_dim)
            )
            children, log_prior = self.prior.expand(
                tree.action[rows, leaf_rows],
                cfg.num_samples,
                k,
                task=None if task is None else task[rows],
                noise=(uniform, normal),
                include_anchor=cfg.include_proposal and e == 0,
            )
            # Simulation (eq. 3): one world-model step for all R x k children
            inputs = tree.states[rows, leaf_rows].unsqueeze(1).expand(rows.numel(), k).clone()
            inputs.set("action", children.reshape(rows.numel(), k, *self.action_shape))
            for key, values in non_tensor.items():
                picked = [values[i] for i in rows.tolist()]
                inputs.set(key, torch.stack([NonTensorData(v, batch_size=[k]) for v in picked]))
            t0 = time.perf_counter()
            nxt = self.world_model.step(inputs).get("next")
            t1 = time.perf_counter()
            # Evaluation
            nxt = self.value(nxt)
            t2 = time.perf_counter()
            model_time += t1 - t0
            value_time += t2 - t1
            value = nxt.get(self.value_key).reshape(rows.numel(), k)
            ok = torch.isfinite(value).all(-1) & _finite_rows(
                nxt.select(*self.state_keys), rows.numel()
            )
            if not bool(ok.all()):
                bad = rows[~ok]
                fallback[bad] = True
                active[bad] = False
                rows, leaf_rows = rows[ok], leaf_rows[ok]
                children, log_prior, value = children[ok], log_prior[ok], value[ok]
                nxt = nxt[ok]
                if rows.numel() == 0:
                    continue
            slot = 1 + e * k
            phases.write_children(
                tree,
                leaf_rows,
                slot,
                action=children,
                log_prior=log_prior,
                value=value,
                terminal=nxt.get("done").reshape(rows.numel(), k),
                states=nxt.select(*self.state_keys),
                rows=rows,
                visit_prior=cfg.visit_prior,
            )
            # Backpropagation (eq. 4)
            phases.backup(tree, leaf_rows, rows)
            expansions[rows] += 1
            if cfg.mode == "descent":
                current[rows] = leaf_rows

        searched = tree.is_expanded(torch.zeros(batch, dtype=torch.long, device=device))
        fallback = fallback | ~searched
        chosen = phases.root_choice(tree, cfg.root_selection)
        kids = tree.children(torch.zeros(batch, dtype=torch.long, device=device))
        best = tree.action[all_rows, kids[all_rows, chosen]]
        action = torch.where(fallback.unsqueeze(-1), proposal, best)
        elapsed = time.perf_counter() - start
        stats = TensorDict(
            {
                "child_action": tree.action.gather(
                    1, kids.unsqueeze(-1).expand(-1, -1, self.action_dim)
                ).reshape(batch, k, *self.action_shape),
                "child_q": tree.q.gather(1, kids),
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
            },
            batch_size=[batch],
            device=device,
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
        return self.prior.task_index(_strings(roots.get(self.instruction_key), roots.shape[0]))


def _unravel(key: NestedKey) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)


def _finite_rows(td: TensorDictBase, rows: int) -> torch.Tensor:
    ok = torch.ones(rows, dtype=torch.bool, device=td.device)
    for value in td.values(True, True):
        if torch.is_tensor(value) and value.is_floating_point():
            ok &= torch.isfinite(value.reshape(rows, -1)).all(-1)
    return ok


def _strings(value, batch: int) -> list:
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
