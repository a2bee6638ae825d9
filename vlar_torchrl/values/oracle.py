"""An oracle value: the simulator's own shaped reward, scaled to ``[0, 1]``.

It stands in for the learned progress value of section 3.4 until one exists, and bounds
what a learned value can do. It is an *oracle*: it reads the true reward that only the
simulator world model can provide, never an image.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from vlar_torchrl.values import OracleRewardValue
    >>> value = OracleRewardValue(reward_scale=10.0)
    >>> td = TensorDict({"reward": torch.tensor([[5.0], [12.0]]),
    ...                  "success": torch.tensor([[False], [False]])}, batch_size=[2])
    >>> value(td)["state_value"].squeeze(-1).tolist()
    [0.5, 1.0]
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["OracleRewardValue"]


class OracleRewardValue(TensorDictModuleBase):
    """``state_value = clamp(reward / reward_scale, 0, 1)``, and 1 where ``success`` is set.

    Meta-World's v3 rewards are shaped task progress in ``[0, 10]`` (10 at success), so
    ``reward_scale=10`` maps them to the ``[0, 1]`` range of the paper's value (eq. 7).
    With a chunked simulator world model, build it with ``reward_reduction="last"`` so the
    reward is that of the state reached, not a sum.

    Args:
        reward_scale: the reward that means "done"; rewards are divided by it.
        reward_key: where the world model writes the reward.
        success_key: where it writes success (``None`` to ignore success).
        out_key: the value key, ``"state_value"`` by TorchRL's convention.
    """

    #: the simulator's own reward: planners need no gate against its noise
    #: (:meth:`~vlar_torchrl.search.config.HorizonConfig.for_value`)
    exact = True

    def __init__(
        self,
        reward_scale: float = 10.0,
        *,
        reward_key: str = "reward",
        success_key: str | None = "success",
        out_key: str = "state_value",
    ):
        super().__init__()
        if not (reward_scale > 0 and math.isfinite(reward_scale)):
            raise ValueError(f"reward_scale must be a finite number > 0, got {reward_scale}")
        self.reward_scale = float(reward_scale)
        self.reward_key = reward_key
        self.success_key = success_key
        self.in_keys = [reward_key] + ([success_key] if success_key else [])
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        reward = tensordict.get(self.reward_key)
        # NaN stays NaN (clamp keeps it), so the planner's non-finite fallback still fires
        value = (reward.float() / self.reward_scale).clamp(0.0, 1.0)
        if self.success_key is not None and self.success_key in tensordict.keys():
            success = tensordict.get(self.success_key).reshape(value.shape)
            value = torch.where(success, torch.ones_like(value), value)
        tensordict.set(self.out_keys[0], value)
        return tensordict
