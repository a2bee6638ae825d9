"""A policy with the horizon search's corrections: data for a world model of the search.

The horizon search (:mod:`vlar_torchrl.search.horizon`) imagines, for each of its k
children, a correction ``c`` held for ``H`` steps on top of the base policy, then ``R``
steps of the base (or its rollout policy) alone. A world model trained on the base's
episodes never saw a held correction; its predictions, and its success head, are
weakest on exactly the branches the search compares. :class:`HeldCorrection` collects
such branches in the simulator: it wraps any policy and, in every ``period`` steps of an
episode, with probability ``rate``, adds a seeded random correction of norm ``scale`` in
the ``dims`` of the action for the first ``hold`` steps (the search's ``"directions"``
children: ``H`` = ``hold``, ``H + R`` = ``period``), then lets the policy act alone.

The correction is a pure function of ``(seed, episode_seed, step_count // period)``
(counter-based draws, :mod:`vlar_torchrl.search.counter_rng`): the same episode gets the
same corrections whatever its batch slot, and the wrapper keeps no state.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> from vlar_torchrl.policies.held_correction import HeldCorrection
    >>> zero = TensorDictModule(lambda s: torch.zeros(*s.shape[:-1], 4),
    ...                         in_keys=[("observation", "state")], out_keys=["action"])
    >>> policy = HeldCorrection(zero, scale=0.5, hold=2, period=4, rate=1.0)
    >>> td = TensorDict({("observation", "state"): torch.zeros(4, 39),
    ...                  "episode_seed": torch.full((4, 1), 7),
    ...                  "step_count": torch.arange(4).reshape(4, 1)}, batch_size=[4])
    >>> a = policy(td)["action"]
    >>> [round(float(x), 3) for x in a[:, :3].norm(dim=-1)]  # held 2 steps, then none
    [0.5, 0.5, 0.0, 0.0]
    >>> bool((a[0] == a[1]).all()), float(a[:, 3].abs().sum())
    (True, 0.0)
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from vlar_torchrl.search import counter_rng
from vlar_torchrl.search.corrections import direction_corrections

__all__ = ["HeldCorrection"]

EPISODE_SEED = "episode_seed"
STEP_COUNT = "step_count"


class HeldCorrection(TensorDictModuleBase):
    """``policy``'s action plus a correction held for ``hold`` of every ``period`` steps.

    ``action_t = clip(policy(s_t) + c_j * [t mod period < hold] * [u_j < rate], low, high)``
    with ``j = t // period``, ``c_j`` of norm ``scale`` in a seeded uniform direction of
    the ``dims`` subspace and ``u_j`` a seeded uniform draw, both functions of
    ``(seed, episode_seed, j)``.

    Reads the policy's in_keys, ``"episode_seed"`` and ``"step_count"`` ``[*B, 1]`` (as
    :class:`~vlar_torchrl.envs.MetaWorldEnv` writes them); writes ``action_key``.

    Args:
        policy: the TensorDict module that acts (the base, or its rollout policy).
        scale: norm of the correction, in action units (the search's ``scales``).
        hold: steps a correction is held (the search's ``horizon`` H).
        period: steps between two draws (the search's ``horizon + continuation``).
        rate: probability that a period gets a correction (0: the policy alone).
        dims: the action dims that get corrected (the search's ``correction_dims``).
        seed: seed of the corrections.
        low, high: the action bounds the corrected action is clipped to.
        action_key: the key the policy writes its action to.
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        *,
        scale: float = 0.5,
        hold: int = 8,
        period: int = 24,
        rate: float = 0.5,
        dims: tuple[int, ...] = (0, 1, 2),
        seed: int = 0,
        low: float = -1.0,
        high: float = 1.0,
        action_key="action",
    ):
        super().__init__()
        if not (math.isfinite(scale) and scale >= 0):
            raise ValueError(f"scale must be a finite number >= 0, got {scale!r}")
        if not 1 <= hold <= period:
            raise ValueError(f"need 1 <= hold <= period, got hold {hold}, period {period}")
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"rate must be in [0, 1], got {rate!r}")
        if not dims or len(set(dims)) != len(dims) or min(dims) < 0:
            raise ValueError(f"dims must be distinct action indices >= 0, got {dims!r}")
        if not low < high:
            raise ValueError(f"need low < high, got {low}, {high}")
        self.policy = policy
        self.scale, self.hold, self.period, self.rate = float(scale), hold, period, rate
        self.dims, self.seed, self.low, self.high = tuple(dims), int(seed), low, high
        self.action_key = action_key
        extra = [k for k in (EPISODE_SEED, STEP_COUNT) if k not in policy.in_keys]
        self.in_keys = list(policy.in_keys) + extra
        self.out_keys = list(policy.out_keys)

    def correction(self, episode_seed: torch.Tensor, step: torch.Tensor, width: int):
        """``[N, width]`` corrections of episodes ``episode_seed`` ``[N]`` at steps ``[N]``."""
        if max(self.dims) >= width:
            raise ValueError(f"dims {self.dims} do not fit an action of width {width}")
        keys = counter_rng.stream_key(episode_seed, self.seed, step // self.period)
        mask = torch.zeros(width, dtype=torch.bool)
        mask[list(self.dims)] = True
        # the search's own draw: child 1 of direction_corrections around no correction
        c = direction_corrections(
            keys, torch.zeros(keys.shape[0], width), 2, dims=mask, scales=(self.scale,)
        )[:, 1]
        on = counter_rng.uniform(counter_rng.stream_key(keys, 1), (1,))[:, 0] < self.rate
        on = on & (step % self.period < self.hold)
        return c * on[:, None].float()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in (EPISODE_SEED, STEP_COUNT):
            if key not in tensordict.keys():
                raise KeyError(
                    f"HeldCorrection reads {key!r} to key its corrections, and the input "
                    f"has {list(tensordict.keys())}: use an env that writes it "
                    "(vlar_torchrl.envs.MetaWorldEnv)"
                )
        tensordict = self.policy(tensordict)
        action = tensordict.get(self.action_key)
        flat = action.reshape(-1, action.shape[-1])
        seeds = tensordict.get(EPISODE_SEED).reshape(-1).long().cpu()
        steps = tensordict.get(STEP_COUNT).reshape(-1).long().cpu()
        if seeds.shape[0] != flat.shape[0]:
            raise ValueError(
                f"'episode_seed' has {seeds.shape[0]} entries for {flat.shape[0]} actions"
            )
        c = self.correction(seeds, steps, flat.shape[-1]).to(flat)
        corrected = (flat + c).clamp(self.low, self.high).reshape(action.shape)
        tensordict.set(self.action_key, corrected)
        return tensordict
