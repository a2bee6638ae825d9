"""A value that knows only success: 1 where the world model predicts it, else 0.

It is the ablation of the value itself. The horizon search already scores a leaf 1 where
its rollout reached success (the simulator's flag, or the learned world models' success
head); with this value that is *all* it scores, so a correction replaces the base's only
where it reaches success within the look-ahead and the base's own branch does not. What
a trained value adds to the search is measured against it.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from vlar_torchrl.values import PredictedSuccessValue
    >>> td = TensorDict({"success": torch.tensor([[True], [False]])}, batch_size=[2])
    >>> PredictedSuccessValue()(td)["state_value"].squeeze(-1).tolist()
    [1.0, 0.0]
"""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["PredictedSuccessValue"]


class PredictedSuccessValue(TensorDictModuleBase):
    """``state_value = 1.0`` where ``success`` is set, else ``0.0``.

    Args:
        success_key: where the world model writes its success flag.
        out_key: the value key, ``"state_value"`` by TorchRL's convention.
    """

    def __init__(self, *, success_key: NestedKey = "success", out_key: NestedKey = "state_value"):
        super().__init__()
        self.in_keys = [success_key]
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        success = tensordict.get(self.in_keys[0], None)
        if success is None:
            raise KeyError(
                f"the success value reads {self.in_keys[0]!r}, which this tensordict lacks "
                f"(keys {sorted(map(str, tensordict.keys(True, True)))}); use it on a world "
                "model that predicts success (the simulator, a state or image world model)"
            )
        value = success.to(torch.get_default_dtype())
        if value.shape[-1:] != (1,):
            value = value.unsqueeze(-1)
        tensordict.set(self.out_keys[0], value)
        return tensordict
