"""A world model and a value as one planning env: reward is the change in value.

TorchRL's ``CEMPlanner`` and ``MPPIPlanner`` maximise the sum of an env's rewards over a
horizon. Our world models predict states, not rewards; the reasoner scores states with a
progress value. This env gives the planners the reasoner's objective: the reward of a
step is ``V(s') - V(s)``, so a plan's return is ``V(s_H) - V(s_0)`` (the sum telescopes),
and the value of the state the plan reaches is what is maximised.

Both planners start every call from ``N(0, I)`` (measured on TorchRL 0.14: the initial
mean and standard deviation are hard-coded). To warm-start them at the VLA's action the
env's action is an offset ``u`` from an anchor carried in the state: the world model
steps ``clip(anchor + action_scale * u)``, so the planners' first distribution is
``N(a_VLA, action_scale^2)`` in the real action space.

Examples:
    >>> import torch
    >>> from vlar_torchrl.envs import make_env
    >>> from vlar_torchrl.search.value_delta_env import ValueDeltaEnv
    >>> from vlar_torchrl.values import OracleRewardValue
    >>> from vlar_torchrl.world_models import SimulatorWorldModel
    >>> env = make_env("reach", render=False, return_sim_state=True)
    >>> planning_env = ValueDeltaEnv(
    ...     SimulatorWorldModel(make_env("reach", render=False, return_sim_state=True)),
    ...     OracleRewardValue(), action_scale=0.2)
    >>> roots = planning_env.reset(env.reset().expand(3).clone(),
    ...                            anchor=torch.zeros(3, 4))
    >>> nxt = planning_env.step(roots.set("action", torch.randn(3, 4)))["next"]
    >>> nxt["reward"].shape, nxt["planner", "anchor"].shape
    (torch.Size([3, 1]), torch.Size([3, 4]))
"""

from __future__ import annotations

import math
import time

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

__all__ = ["ValueDeltaEnv"]

ANCHOR = ("planner", "anchor")
VALUE = ("planner", "value")
ENDED = ("planner", "ended")


class ValueDeltaEnv(ModelBasedEnvBase):
    """``world_model`` stepping ``clip(anchor + action_scale * u)``, rewarded ``V(s') - V(s)``.

    Its state is the world model's state plus ``("planner", "anchor")`` (the action the
    offsets are taken from, carried unchanged), ``("planner", "value")`` (the value of
    the current state, carried so each step costs one value call) and ``("planner",
    "ended")`` (the world model said done: the plan earns no more reward and keeps its
    value, as the planners would mask it; the env itself is never done, since TorchRL's
    rollouts would reset such a plan). ``reset(td, anchor=)``
    sets both; the root's value is taken as 0: it is the same for every plan from a root,
    so neither CEM's ranking nor MPPI's normalised weights change, and the roots need no
    value call (an oracle value could not score them: it reads a predicted reward). The
    offset ``u`` is bounded to ``[-offset_limit, offset_limit]``; TorchRL's planners clip
    their samples to it.

    ``model_time_s`` and ``value_time_s`` add up the seconds spent in each model.

    Args:
        world_model: a ``ModelBasedEnvBase`` with batch size ``()`` and action ``"action"``.
        value: a TensorDict module writing ``value_key`` ``[..., 1]`` from the world
            model's observations.
        action_scale: sigma of the warm start around the anchor (action units per unit
            of ``u``).
        offset_limit: bound of ``u``; the stepped action is also clipped to the world
            model's action bounds.
        value_key: the value's output key.
    """

    def __init__(
        self,
        world_model: ModelBasedEnvBase,
        value: TensorDictModuleBase,
        *,
        action_scale: float = 0.2,
        offset_limit: float = 3.0,
        value_key: NestedKey = "state_value",
    ):
        if world_model.batch_size != torch.Size([]):
            raise ValueError(
                f"the world model must have batch size (), got {tuple(world_model.batch_size)}"
            )
        if not (action_scale > 0 and math.isfinite(action_scale)):
            raise ValueError(f"action_scale must be finite and > 0, got {action_scale}")
        # ModelBasedEnvBase holds one module as ``world_model``: here the value, since the
        # dynamics are the wrapped env ``inner``
        super().__init__(value, device=world_model.device, batch_size=torch.Size([]))
        self.inner = world_model
        self.action_scale = float(action_scale)
        self.value_key = value_key
        shape = tuple(world_model.action_spec.shape)
        space = getattr(world_model.action_spec, "space", None)
        inf = torch.full(shape, math.inf, device=self.device)
        self._low = space.low.to(self.device) if space is not None else -inf
        self._high = space.high.to(self.device) if space is not None else inf
        self.observation_spec = world_model.observation_spec.clone()
        self.observation_spec[ANCHOR] = Unbounded(shape, device=self.device)
        self.observation_spec[VALUE] = Unbounded((1,), device=self.device)
        self.state_spec = world_model.state_spec.clone()
        self.action_spec = Bounded(-offset_limit, offset_limit, shape, device=self.device)
        self.reward_spec = Unbounded((1,), device=self.device)
        self.observation_spec[ENDED] = Unbounded((1,), dtype=torch.bool, device=self.device)
        # never done: a plan that ends (the world model's done) is held where it ended by
        # ``("planner", "ended")``; a done would make TorchRL's rollouts reset it
        self.model_time_s = 0.0
        self.value_time_s = 0.0
        #: ``[B]`` whether any plan from each root (the reset's batch) got a finite value
        self.scored = torch.zeros(0, dtype=torch.bool)

    def action_of(self, offset: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        """The real action of offset ``u``: ``clip(anchor + action_scale * u)``."""
        action = anchor + self.action_scale * offset
        return torch.maximum(torch.minimum(action, self._high), self._low)

    def _score(self, td: TensorDictBase) -> torch.Tensor:
        t0 = time.perf_counter()
        value = self.world_model(td.clone(False)).get(self.value_key)
        self.value_time_s += time.perf_counter() - t0
        return value.reshape(*td.batch_size, 1).to(torch.float32)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        anchor = kwargs.get("anchor")
        if tensordict is None or anchor is None:
            raise KeyError(
                "ValueDeltaEnv.reset needs the root states (the world model's state) and "
                "anchor=: the actions the planners' offsets start from"
            )
        out = tensordict.clone(False)
        out.set(ANCHOR, anchor.to(self.device).reshape(*out.batch_size, *self.action_spec.shape))
        out.set(VALUE, torch.zeros(*out.batch_size, 1, device=self.device))
        out.set(ENDED, torch.zeros(*out.batch_size, 1, dtype=torch.bool, device=self.device))
        out.update(self.full_done_spec.zero(out.batch_size))
        rows = out.batch_size[0] if out.batch_dims else 1
        self.scored = torch.zeros(rows, dtype=torch.bool, device=self.device)
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        anchor = tensordict.get(ANCHOR)
        inner = tensordict.exclude("planner", "action", "next")
        inner.set("action", self.action_of(tensordict.get("action"), anchor))
        t0 = time.perf_counter()
        nxt = self.inner.step(inner).get("next")
        self.model_time_s += time.perf_counter() - t0
        value = self._score(nxt)
        before, ended = tensordict.get(VALUE), tensordict.get(ENDED)
        finite = torch.isfinite(value)
        if self.scored.numel():  # the planners expand the roots' batch [B] to [B, plans]
            self.scored |= finite.reshape(self.scored.numel(), -1).any(-1)
        # a non-finite prediction is no progress (the plan through it is not chosen); a
        # plan that ended earns nothing more and keeps its value
        reward = torch.where(finite, value - before, -torch.ones_like(value))
        reward = torch.where(ended, torch.zeros_like(reward), reward)
        value = torch.where(finite & ~ended, value, before)
        done = nxt.get("done", None)
        out = nxt.exclude(*self.inner.full_done_spec.keys(True, True))
        out.set(ANCHOR, anchor)
        out.set(VALUE, value)
        out.set(ENDED, ended | (done.reshape(ended.shape) if done is not None else ended))
        out.set("reward", reward)
        out.update(self.full_done_spec.zero(out.batch_size))
        return out
