"""The value as a head on the image world model's latent (the paper's reward head).

VLA-Reasoner's world model predicts future visual tokens, and its reward head scores
task progress from those tokens, so that no separate value network has to encode
imagined frames. :class:`LatentProgressValue` is that head in our image world model:
``state_value = sigmoid(h(z))`` (eq. 7's progress target) of the latent
``("observation", "latent")`` the model writes at its roots (``reset``) and at every
imagined step, with the head :class:`~vlar_torchrl.world_models.ImageLatentModel`
holds when built with ``progress_head=True`` (trained with the model by ``vlar train
image-world-model --model.progress-head``). It shares the world model's networks: it
is built from the model, and saved and loaded with it.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from vlar_torchrl.values import LatentProgressValue
    >>> from vlar_torchrl.world_models import ImageWorldModel, ImageWorldModelConfig
    >>> model = ImageWorldModel(ImageWorldModelConfig(latent_dim=16, channels=4, hidden=32,
    ...                                               progress_head=True))
    >>> value = LatentProgressValue(model)
    >>> roots = TensorDict({("observation", "image"): torch.zeros(2, 3, 64, 64,
    ...                     dtype=torch.uint8), ("observation", "state"): torch.zeros(2, 39)},
    ...                    batch_size=[2])
    >>> value(model.reset(roots))["state_value"].shape
    torch.Size([2, 1])
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from vlar_torchrl.world_models.image_latent import LATENT, ImageLatentModel, ImageWorldModel

__all__ = ["LatentProgressValue"]


class LatentProgressValue(TensorDictModuleBase):
    """``state_value = sigmoid(progress_head(z))`` of an image world model's latent.

    Reads ``("observation", "latent")`` ``[*B, Z]``, writes ``"state_value"`` ``[*B, 1]``
    in [0, 1]; any leading batch shape (the planner scores ``[B, k]`` children at once).

    Args:
        world_model: an :class:`~vlar_torchrl.world_models.ImageWorldModel` (or its
            :class:`~vlar_torchrl.world_models.ImageLatentModel`) built with
            ``progress_head=True``.
    """

    def __init__(self, world_model: ImageWorldModel | ImageLatentModel):
        super().__init__()
        nets = world_model.networks if isinstance(world_model, ImageWorldModel) else world_model
        if not isinstance(nets, ImageLatentModel):
            raise TypeError(
                f"LatentProgressValue reads an image world model's latent; got "
                f"{type(world_model).__name__}"
            )
        if nets.progress_head is None:
            raise ValueError(
                "this image world model has no progress head (progress_head=False): train "
                "one with `vlar train image-world-model --model.progress-head`, or score "
                "its frames with an image value (`vlar train value --value.input image`)"
            )
        self.nets = nets
        self.in_keys = [LATENT]
        self.out_keys = ["state_value"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        latent = tensordict.get(LATENT)
        width = self.nets.config.latent_dim
        if latent.shape[-1] != width:
            raise ValueError(
                f"{LATENT} must have shape [*batch, {width}], got {tuple(latent.shape)}"
            )
        logit = self.nets.progress_logit(latent.reshape(-1, width).float())
        tensordict.set("state_value", torch.sigmoid(logit).reshape(*latent.shape[:-1], 1))
        return tensordict
