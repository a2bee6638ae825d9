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

from dataclasses import asdict

import torch
from tensordict import NestedKey, NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import NonTensor
from torchrl.data.vla import ACTION_CHUNK_KEY, ACTION_KEY
from torchrl.envs.model_based import ModelBasedEnvBase

__all__ = [
    "RepeatedValues",
    "RootPlannerBase",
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
