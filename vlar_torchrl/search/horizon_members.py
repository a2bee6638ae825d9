"""The world models a horizon search asks: one, or the members of a committee.

:class:`~vlar_torchrl.search.horizon.HorizonPlanner` imagines every child in each member
(:class:`~vlar_torchrl.world_models.committee.WorldModelCommittee`) and combines their
scores. Its tree holds the union of the members' state entries; each member is given
the roots without the entries only another member reads (a history one does not read),
and each recorded child state comes from the first member that has it.

Example:
    >>> from vlar_torchrl.envs import make_env
    >>> from vlar_torchrl.policies import ScriptedExpert
    >>> from vlar_torchrl.search.horizon_members import horizon_members
    >>> from vlar_torchrl.world_models import SimulatorWorldModel
    >>> model = SimulatorWorldModel(make_env("reach", render=False, return_sim_state=True))
    >>> members, state_keys, _ = horizon_members(model, ScriptedExpert("reach"))
    >>> len(members), members[0].foreign, ("observation", "state") in state_keys
    (1, [], True)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.envs.model_based import ModelBasedEnvBase

from vlar_torchrl.world_models.committee import WorldModelCommittee

from .base import roots_with_model_state, unravel, world_model_keys
from .horizon_checks import check_disagreement, check_rollout_policy

__all__ = ["Member", "horizon_members", "member_scores", "members_roots", "recorded_states"]


@dataclass
class Member:
    """One world model the search asks, and the tree's entries it does not read."""

    model: ModelBasedEnvBase
    state_keys: list
    foreign: list  # the tree's state entries only other members read

    def leaves(self, state_leaves: list) -> list:
        """The tree's state leaves this member records."""
        foreign = {unravel(k) for k in self.foreign}
        return [k for k in state_leaves if unravel(k) not in foreign]


def horizon_members(
    world_model,
    rollout_policy,
    *,
    instruction_key: NestedKey = "language_instruction",
    context_keys: tuple = ("episode_seed",),
    max_depth: int = 1,
    disagreement_penalty: float = 0.0,
    disagreement_key: NestedKey = ("observation", "state_std"),
) -> tuple[list[Member], list, list]:
    """``(members, state_keys, non_tensor_keys)`` of a world model or a committee, each
    member checked against the rollout policy (and its disagreement, when read).

    ``state_keys`` is the union of the members' (the primary's first); a committee with
    ``max_depth > 1`` is refused, as a child's state would be one member's.
    """
    committee = isinstance(world_model, WorldModelCommittee)
    models = list(world_model.members) if committee else [world_model]
    if committee and max_depth > 1:
        raise ValueError(
            f"a committee of world models scores the root's children only, but max_depth is "
            f"{max_depth}: a deeper child's state would be one member's; use max_depth 1 "
            "or one world model"
        )
    per_model, state_keys, non_tensor_keys = [], [], []
    for model in models:
        if model.batch_size != torch.Size([]):
            raise ValueError(
                "the world model must have batch size () so it accepts [B, k] inputs, got "
                f"{tuple(model.batch_size)}"
            )
        keys, texts = world_model_keys(model)
        per_model.append(keys)
        state_keys += [k for k in keys if unravel(k) not in {unravel(s) for s in state_keys}]
        non_tensor_keys += [k for k in texts if k not in non_tensor_keys]
    # the instruction does not change along a branch: a world model that does not
    # predict it (a state model) gets the root's, as the rollout policy reads it
    if unravel(instruction_key) not in {unravel(k) for k in non_tensor_keys}:
        non_tensor_keys.append(instruction_key)
    members = []
    for model, keys in zip(models, per_model):
        check_rollout_policy(rollout_policy, model, [*keys, *non_tensor_keys, *context_keys])
        check_disagreement(disagreement_penalty, model, disagreement_key)
        own = {unravel(k) for k in keys}
        members.append(Member(model, keys, [k for k in state_keys if unravel(k) not in own]))
    return members, state_keys, non_tensor_keys


def members_roots(members: list[Member], roots: TensorDictBase) -> TensorDictBase:
    """The roots with every member's state (:func:`~.base.roots_with_model_state`)."""
    for member in members:
        roots = roots_with_model_state(member.model, roots, member.state_keys)
    return roots


def recorded_states(recorded: list[TensorDictBase], state_leaves: list) -> list:
    """Each tree leaf's recorded children: from the first member that recorded it."""
    have = [set(td.keys(True, True)) for td in recorded]  # each member's keys, listed once
    return [next(td.get(k) for td, keys in zip(recorded, have) if k in keys) for k in state_leaves]


def member_scores(members: list, batch: int, num_children: int, device) -> torch.Tensor | None:
    """Zeros ``[B, k, M]`` for a committee's per-member scores of the root children
    (``SearchStats.child_member_q``); ``None`` for a single world model."""
    if len(members) < 2:
        return None
    return torch.zeros(batch, num_children, len(members), device=device)
