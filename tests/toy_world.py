"""A small differentiable-free world model for planner tests: a point mass in the plane.

``s' = s + action`` (or the sum of a chunk), value ``exp(-|s' - goal|)``. It is a real
``ModelBasedEnvBase`` (TorchRL's world-model env contract), not a mock of the simulator:
the planner is written against that contract, and this model makes its results easy to
predict by hand.

This is a world *model* for the planner. The point-mass *benchmark* (a real environment
with exact save/restore, a scripted expert and a suite, run by ``vlar eval --benchmark
point-mass``) is :mod:`vlar_torchrl.envs.point_mass`.
"""

from __future__ import annotations

import time

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase


class PointMassDynamics(TensorDictModuleBase):
    in_keys = [("observation", "state"), "action"]
    out_keys = [("observation", "state"), "reward", "done", "terminated", "truncated"]

    def __init__(
        self, delay_s: float = 0.0, nan_rows: tuple[int, ...] = (), done_within: float | None = None
    ):
        super().__init__()
        self.delay_s = delay_s
        self.nan_rows = nan_rows
        self.done_within = done_within  # done where the mass ends this close to (0.5, 0.5)
        self.calls = 0

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        self.calls += 1
        if self.delay_s:
            time.sleep(self.delay_s)
        state = td.get(("observation", "state"))
        action = td.get("action")
        if action.dim() == state.dim() + 1:  # a chunk: [..., H, A]
            action = action.sum(-2)
        nxt = state + action
        if self.nan_rows:
            rows = torch.tensor(self.nan_rows)
            marker = td.get(("observation", "marker"))
            bad = torch.isin(marker[..., 0].long(), rows)
            nxt = torch.where(bad.unsqueeze(-1), torch.full_like(nxt, float("nan")), nxt)
        td.set(("observation", "state"), nxt)
        td.set("reward", torch.zeros(*nxt.shape[:-1], 1))
        flags = torch.zeros(*nxt.shape[:-1], 1, dtype=torch.bool)
        if self.done_within is not None:
            goal = torch.tensor([0.5, 0.5])
            flags = (nxt - goal).norm(dim=-1, keepdim=True) < self.done_within
        td.set("done", flags)
        td.set("terminated", flags.clone())
        td.set("truncated", flags.clone())
        return td


class PointMassWorld(ModelBasedEnvBase):
    def __init__(self, chunk_size: int | None = None, **dynamics_kwargs):
        super().__init__(PointMassDynamics(**dynamics_kwargs), batch_size=torch.Size([]))
        self.observation_spec = Composite(
            observation=Composite(state=Unbounded(shape=(2,)), marker=Unbounded(shape=(1,)))
        )
        shape = (2,) if chunk_size is None else (chunk_size, 2)
        self.action_spec = Bounded(-1.0, 1.0, shape=shape)
        self.reward_spec = Unbounded(shape=(1,))

    def _reset(self, td=None, **kwargs):
        raise NotImplementedError("the planner never resets its world model")


def distance_value(goal=(0.5, 0.5)) -> TensorDictModule:
    """The toy's exact value (no learned noise to gate against, as the oracle's)."""
    goal = torch.tensor(goal)
    value = TensorDictModule(
        lambda s: torch.exp(-(s - goal).norm(dim=-1, keepdim=True)),
        in_keys=[("observation", "state")],
        out_keys=["state_value"],
    )
    value.exact = True
    return value
