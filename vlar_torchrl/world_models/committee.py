"""A committee of world models: every member imagines the same children, their scores combine.

Two learned world models trained differently (one that reads the previous steps, one
that does not) are wrong on different branches: on the development layouts the two
builds around ACT fix 28 of the same layouts and 19 others, and break different ones
(BENCHMARKS.md, "A committee of world models"). The horizon search asks every member
about the same k children from the same roots (one batched rollout per member) and
scores each child by the members' scores combined (:meth:`WorldModelCommittee.combine_scores`):

* ``"mean"``: their average. A child that one member calls a success and the other
  does not lands between the two.
* ``"min"``: the lowest. A child is scored as a success only when every member
  calls it one (the pessimistic committee).

A committee of M members costs M times one model's world-model steps per decision (the
search's ``world_model_steps`` counts them all).

Nothing here is in the paper. It is a variance-reduction device of the same kind as
the ensemble inside :class:`~vlar_torchrl.world_models.StateEnsembleWorldModel`, but
across models with different inputs, so it cannot be one ensemble.

A committee is not an env of its own: the members' states differ after one step (and
one may carry a history the other does not read), so a single ``step`` has no one next
state to return. Only the horizon search, whose children are scored once after their
edge (``max_depth`` 1), reads it; every other planner is refused when it is built.

Examples:
    >>> import torch
    >>> from vlar_torchrl.envs import make_env
    >>> from vlar_torchrl.world_models import SimulatorWorldModel
    >>> from vlar_torchrl.world_models.committee import WorldModelCommittee
    >>> def member():
    ...     return SimulatorWorldModel(make_env("reach", render=False, return_sim_state=True))
    >>> committee = WorldModelCommittee([member(), member()], combine="min")
    >>> committee.combine_scores(torch.tensor([[0.2, 0.9], [0.5, 0.4]]))
    tensor([0.2000, 0.4000])
    >>> tuple(committee.action_spec.shape), len(committee.members)
    ((4,), 2)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torchrl.envs.model_based import ModelBasedEnvBase

__all__ = ["COMBINE_RULES", "WorldModelCommittee"]

#: How a committee's member scores of one child become its score.
COMBINE_RULES = ("mean", "min")


class WorldModelCommittee(nn.Module):
    """Several ``ModelBasedEnvBase`` world models asked about the same branches.

    Args:
        members: two or more world models with batch size ``()`` and the same action
            shape. The first one is the committee's primary: its action spec is the
            committee's, and a planner's recorded data (the value's sibling trace) come
            from it.
        combine: one of :data:`COMBINE_RULES`.
    """

    def __init__(self, members: Sequence[ModelBasedEnvBase], combine: str = "mean"):
        super().__init__()
        members = list(members)
        if len(members) < 2:
            raise ValueError(
                f"a committee needs at least two world models, got {len(members)}: pass one "
                "world model on its own"
            )
        if combine not in COMBINE_RULES:
            raise ValueError(f"combine must be one of {COMBINE_RULES}, got {combine!r}")
        for i, model in enumerate(members):
            if not isinstance(model, ModelBasedEnvBase):
                raise TypeError(
                    f"committee member {i} is a {type(model).__name__}, not a TorchRL "
                    "ModelBasedEnvBase"
                )
            if model.batch_size != torch.Size([]):
                raise ValueError(
                    f"committee member {i} has batch size {tuple(model.batch_size)}; every "
                    "member must have batch size () so it accepts [B, k] inputs"
                )
        devices = {torch.device(model.device) for model in members}
        if len(devices) > 1:
            raise ValueError(
                f"the committee's members are on different devices {sorted(map(str, devices))}: "
                "build every member with the same device="
            )
        shape = tuple(members[0].action_spec.shape)
        for i, model in enumerate(members[1:], start=1):
            if tuple(model.action_spec.shape) != shape:
                raise ValueError(
                    f"committee member {i} steps actions of shape "
                    f"{tuple(model.action_spec.shape)}, member 0 of shape {shape}: the "
                    "members must imagine the same actions"
                )
        self.members = nn.ModuleList(members)
        self.combine = combine

    @property
    def action_spec(self):
        """The primary member's action spec (every member's has its shape)."""
        return self.members[0].action_spec

    @property
    def batch_size(self) -> torch.Size:
        return torch.Size([])

    @property
    def device(self):
        return self.members[0].device

    @property
    def observation_spec(self):
        """Every member's observations (the primary's where two declare one key): what the
        roots must hold for the committee to start from them."""
        spec = self.members[0].observation_spec.clone()
        have = set(spec.keys(True, True))
        for model in self.members[1:]:
            for key in model.observation_spec.keys(True, True):
                if key not in have:
                    spec[key] = model.observation_spec[key].clone()
                    have.add(key)
        return spec

    def combine_scores(self, scores: torch.Tensor) -> torch.Tensor:
        """``[M, N] -> [N]``: each child's score from its ``M`` members' scores."""
        if scores.ndim < 1 or scores.shape[0] != len(self.members):
            raise ValueError(
                f"expected the scores of the {len(self.members)} members on the first dim, "
                f"got shape {tuple(scores.shape)}"
            )
        if self.combine == "min":
            return scores.min(0).values
        return scores.mean(0)

    def extra_repr(self) -> str:
        return f"combine={self.combine!r}"
