"""TorchRL's CEM and MPPI planners as peers of the MCTS planner, on the same models.

:class:`MPCPlanner` runs ``torchrl.modules.CEMPlanner`` or ``MPPIPlanner`` on a
:class:`~vlar_torchrl.search.value_delta_env.ValueDeltaEnv` (the world model, rewarded
by the change in the progress value, acting in offsets from the VLA's action so the first
sampling distribution is ``N(a_VLA, action_scale^2)``: the warm start TorchRL's planners do
not offer themselves). It has the MCTS planner's contract (``search(roots)``,
``empty_stats``, ``state_keys``, ``action_shape``), so
:class:`~vlar_torchrl.reasoner.VLAReasoner` takes either and blends its action by eq. 1.

A decision costs ``optim_steps * num_candidates * planning_horizon`` world-model steps
(:attr:`MPCConfig.world_model_steps`), in ``optim_steps * planning_horizon`` batched
calls.

TorchRL's planners draw their noise from torch's global generator; the search forks it
and seeds it from ``seed`` and the roots' keys, so the same seed and the same batch give
the same actions. Unlike the MCTS planner's, the draws depend on the batch's make-up.

Examples:
    >>> import torch
    >>> from vlar_torchrl.envs import make_env
    >>> from vlar_torchrl.search.mpc import MPCConfig, MPCPlanner
    >>> from vlar_torchrl.values import OracleRewardValue
    >>> from vlar_torchrl.world_models import SimulatorWorldModel
    >>> env = make_env("reach", render=False, return_sim_state=True)
    >>> planner = MPCPlanner(
    ...     SimulatorWorldModel(make_env("reach", render=False, return_sim_state=True)),
    ...     OracleRewardValue(), MPCConfig(method="cem", num_candidates=4, top_k=2))
    >>> td = env.reset()
    >>> td["reasoner", "proposal"] = torch.zeros(4)
    >>> planner(td)["reasoner", "action"].shape
    torch.Size([4])
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules import CEMPlanner, MPPIPlanner
from torchrl.objectives.value import TDLambdaEstimator

from .base import RootPlannerBase, world_model_keys
from .contract import empty_search_stats
from .value_delta_env import VALUE, ValueDeltaEnv

__all__ = ["MPC_METHODS", "MPCConfig", "MPCPlanner"]

MPC_METHODS = ("cem", "mppi")


@dataclass
class MPCConfig:
    """Options of :class:`MPCPlanner`.

    Attributes:
        method: ``"cem"`` (TorchRL's ``CEMPlanner``) or ``"mppi"`` (``MPPIPlanner``).
        planning_horizon: steps of each candidate plan.
        optim_steps: refinement iterations.
        num_candidates: plans sampled per iteration.
        top_k: elite plans kept per iteration.
        temperature: MPPI's inverse temperature on the plans' returns.
        action_scale: sigma of the first sampling distribution around the VLA's action.
        seed: seed of the planners' draws.
    """

    method: str = "cem"
    planning_horizon: int = 2
    optim_steps: int = 3
    num_candidates: int = 8
    top_k: int = 2
    temperature: float = 1.0
    action_scale: float = 0.2
    seed: int = 0

    def validate(self) -> None:
        if self.method not in MPC_METHODS:
            raise ValueError(f"method must be one of {MPC_METHODS}, got {self.method!r}")
        for name in ("planning_horizon", "optim_steps", "num_candidates", "top_k"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.top_k > self.num_candidates:
            raise ValueError(
                f"top_k={self.top_k} > num_candidates={self.num_candidates}: the elite is "
                "drawn from the candidates"
            )
        if self.method == "cem" and self.top_k < 2:
            raise ValueError("CEM refits a standard deviation to its elite: top_k must be >= 2")
        if not (self.action_scale > 0 and math.isfinite(self.action_scale)):
            raise ValueError(f"action_scale must be finite and > 0, got {self.action_scale}")

    @property
    def world_model_steps(self) -> int:
        """World-model steps per decision (per root)."""
        return self.optim_steps * self.num_candidates * self.planning_horizon


class _Return(TensorDictModule):
    """V = 0 for TorchRL's TD(lambda) with gamma = lambda = 1: MPPI's advantage of the
    first step is then the plan's return, V(s_H) - V(s_0), as CEM ranks plans."""

    def __init__(self):
        super().__init__(lambda v: torch.zeros_like(v), in_keys=[VALUE], out_keys=["state_value"])


class MPCPlanner(RootPlannerBase):
    """CEM or MPPI from B roots, warm-started at the proposal; the MCTS planner's contract.

    Reads the world model's state and ``proposal_key``; writes ``action_key`` (the first
    action of the planned sequence, in the real action space) and ``stats_key``. The
    statistics have the MCTS planner's keys with one "child", the returned action:
    ``child_count`` and ``child_visits`` hold the plans evaluated, ``expansions`` the
    iterations, ``child_q`` and ``child_value`` are 0 (TorchRL's planners return no score
    for their plan), and the times are measured as for MCTS.

    Args:
        world_model: a ``ModelBasedEnvBase`` with batch size ``()``.
        value: a TensorDict module writing ``value_key`` from the world model's
            observations.
        config: an :class:`MPCConfig`.
        proposal_key, action_key, stats_key, rng_key_key, value_key: as for
            :class:`~vlar_torchrl.search.MCTSPlanner`.
    """

    def __init__(
        self,
        world_model: ModelBasedEnvBase,
        value: TensorDictModuleBase,
        config: MPCConfig | None = None,
        *,
        proposal_key: NestedKey = ("reasoner", "proposal"),
        action_key: NestedKey = ("reasoner", "action"),
        stats_key: NestedKey = ("reasoner", "search"),
        rng_key_key: NestedKey = ("reasoner", "rng_key"),
        value_key: NestedKey = "state_value",
    ):
        super().__init__()
        config = config or MPCConfig()
        config.validate()
        self._check_world_model(world_model, batch=False)
        self.config = config
        self.world_model = world_model
        self.env = ValueDeltaEnv(
            world_model, value, action_scale=config.action_scale, value_key=value_key
        )
        common = dict(
            planning_horizon=config.planning_horizon,
            optim_steps=config.optim_steps,
            num_candidates=config.num_candidates,
            top_k=config.top_k,
        )
        if config.method == "cem":
            self.optimizer = CEMPlanner(self.env, **common)
        else:
            estimator = TDLambdaEstimator(gamma=1.0, lmbda=1.0, value_network=_Return())
            self.optimizer = MPPIPlanner(
                self.env, estimator, temperature=config.temperature, **common
            )
        self.action_shape = tuple(world_model.action_spec.shape)
        self.action_dim = math.prod(self.action_shape)
        self.state_keys = world_model_keys(world_model)[0]
        self._set_keys(proposal_key, action_key, stats_key, rng_key_key)

    @torch.no_grad()
    def search(self, roots: TensorDictBase) -> tuple[torch.Tensor, TensorDict]:
        """Plan from the ``[B]`` roots; returns the action ``[B, *action_shape]`` and stats."""
        cfg = self.config
        start = time.perf_counter()
        batch = roots.batch_size[0]
        device = self.world_model.device
        roots = self._with_state(roots)
        proposal = roots.get(self.proposal_key).to(device).reshape(batch, *self.action_shape)
        state = roots.select(*self.state_keys).to(device)
        self.env.model_time_s = self.env.value_time_s = 0.0
        start_state = self.env.reset(state, anchor=proposal.float())
        # one seed for the batch, from every root's key (TorchRL draws for all at once)
        seed = int(self._stream_keys(roots, batch, "cpu").sum()) & 0x7FFF_FFFF_FFFF_FFFF
        with torch.random.fork_rng(devices=[] if device.type == "cpu" else [device]):
            torch.manual_seed(seed)
            offset = self.optimizer.planning(start_state)
        action = self.env.action_of(offset, start_state.get(("planner", "anchor")))
        # no finite plan (an action that is not finite, or a value that scored no state
        # of any plan, e.g. NaN weights): the reasoner falls back to the proposal
        fallback = ~torch.isfinite(action.reshape(batch, -1)).all(-1)
        if self.env.scored.numel() == batch:
            fallback |= ~self.env.scored.to(fallback.device)
        keep = fallback.reshape(batch, *[1] * len(self.action_shape))
        action = torch.where(keep, proposal, action)
        stats = self.empty_stats(batch)
        plans = float(cfg.optim_steps * cfg.num_candidates)
        stats.set("child_action", action.reshape(batch, 1, *self.action_shape).float())
        stats.set("child_count", torch.full((batch, 1), plans, device=device))
        stats.set("child_visits", torch.full((batch, 1), plans, device=device))
        stats.set("chosen", torch.where(fallback, -1, 0).to(device))
        stats.set("expansions", torch.full((batch,), cfg.optim_steps, device=device))
        stats.set("fallback", fallback)
        elapsed = time.perf_counter() - start
        for key, seconds in (
            ("time_s", elapsed),
            ("model_time_s", self.env.model_time_s),
            ("value_time_s", self.env.value_time_s),
        ):
            stats.set(key, torch.full((batch,), seconds, dtype=torch.float64, device=device))
        return action, stats

    def empty_stats(self, batch: int) -> TensorDict:
        """Statistics of ``batch`` roots that were not searched (``chosen`` -1, zeros)."""
        return empty_search_stats(batch, 1, self.action_shape, self.world_model.device)
