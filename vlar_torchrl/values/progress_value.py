"""The progress value network of sec. 3.4: ``v = MLP(phi(s))`` in [0, 1] (eq. 7).

``phi`` is the identity for a state value, a small convolutional encoder trained end to
end, or the paper's torchvision ResNet-34, frozen, with ImageNet weights loaded from a
local file (they cannot be downloaded here).

Examples:
    >>> import torch, tempfile
    >>> from tensordict import TensorDict
    >>> from vlar_torchrl.values import ProgressValue, ProgressValueConfig
    >>> value = ProgressValue(ProgressValueConfig(input="state", state_dim=39))
    >>> td = TensorDict({("observation", "state"): torch.zeros(5, 39)}, batch_size=[5])
    >>> v = value(td)["state_value"]
    >>> v.shape, bool(((v >= 0) & (v <= 1)).all())
    (torch.Size([5, 1]), True)
    >>> folder = tempfile.mkdtemp() + "/value"
    >>> value.save_pretrained(folder)
    >>> again = ProgressValue.from_pretrained(folder)
    >>> torch.equal(again(td.clone())["state_value"], v)
    True
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data.vla import IMAGE_KEY, STATE_KEY

from vlar_torchrl.checks import check_device, image_as_float
from vlar_torchrl.encoders import conv_encoder
from vlar_torchrl.pretrained import PretrainedMixin

__all__ = ["ProgressValue", "ProgressValueConfig"]

INPUTS = ("state", "image")
ENCODERS = ("conv", "resnet34")


@dataclass
class ProgressValueConfig:
    """Architecture of a :class:`ProgressValue`.

    Attributes:
        input: ``"state"`` (reads ``("observation", "state")``) or ``"image"`` (reads
            ``("observation", "image")`` uint8 ``[3, H, W]``).
        state_dim: width of the state.
        image_size: side of the images.
        encoder: for images, ``"conv"`` (4 strided convolutions, trained end to end) or
            ``"resnet34"`` (torchvision's, frozen; needs ``backbone_weights``).
        backbone_weights: a local file of ImageNet ResNet-34 weights (torchvision's
            ``resnet34-*.pth``), for ``encoder="resnet34"``.
        hidden: width of the 2-layer MLP head.
        normalize_state: standardise each state dim by a shift and scale the trainer
            sets from its training frames (``vlar train value`` sets them; saved with
            the weights), so that dims of small range (heights, a gripper) weigh as much
            as the others. State input only; off: the state as it is (as before).
    """

    input: str = "state"
    state_dim: int = 39
    image_size: int = 64
    encoder: str = "conv"
    backbone_weights: str | None = None
    hidden: int = 256
    normalize_state: bool = False

    def validate(self) -> None:
        if self.input not in INPUTS:
            raise ValueError(f"input must be one of {INPUTS}, got {self.input!r}")
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        if self.input == "image" and self.encoder == "resnet34":
            if self.backbone_weights is None:
                raise ValueError(
                    "encoder='resnet34' needs ImageNet weights, which cannot be downloaded "
                    "here: pass backbone_weights=<local resnet34 .pth file>, or use "
                    "encoder='conv' (a small encoder trained end to end)"
                )
            if not Path(self.backbone_weights).is_file():
                raise FileNotFoundError(f"backbone_weights {self.backbone_weights} does not exist")
        for name in ("state_dim", "image_size", "hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.normalize_state and self.input != "state":
            raise ValueError("normalize_state standardises a state input: use input='state'")


def _resnet34_encoder(weights: str) -> tuple[nn.Module, int]:
    from torchvision.models import resnet34

    net = resnet34(weights=None)
    fix = "pass torchvision's ImageNet resnet34 weights (resnet34-*.pth)"
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
        missing, _ = net.load_state_dict(state, strict=False)
    except (RuntimeError, AttributeError, TypeError) as err:
        raise ValueError(f"{weights} is not a ResNet-34 checkpoint ({err}); {fix}")
    if missing:
        raise ValueError(
            f"{weights} is not a ResNet-34 checkpoint: {len(missing)} weights are missing "
            f"(first: {missing[0]}); {fix}"
        )
    net.fc = nn.Identity()
    for p in net.parameters():
        p.requires_grad_(False)
    return net.eval(), 512


class ProgressValue(PretrainedMixin, TensorDictModuleBase):
    """``state_value = sigmoid(MLP(phi(obs)))``, trained on progress labels (sec. 3.4).

    Reads ``("observation", "state")`` or ``("observation", "image")`` and writes
    ``"state_value"`` ``[*B, 1]`` in [0, 1]; any leading batch shape, so the planner can
    score ``[B, k]`` imagined children at once. A frozen ResNet-34 stays in eval mode and
    sees ImageNet-normalised 224 px images, as it was trained.

    Args:
        config: the architecture.
        device: where the parameters live (default: the CPU).

    Saved by :meth:`save_pretrained` as ``config.json`` and ``model.safetensors`` (all
    its weights), loaded by :meth:`from_pretrained` (:mod:`vlar_torchrl.pretrained`).
    """

    pretrained_format = "vlar_torchrl.ProgressValue"
    pretrained_name = "ProgressValue"
    pretrained_hint = "train one with `vlar train value`"
    config_class = ProgressValueConfig

    def __init__(self, config: ProgressValueConfig | None = None, *, device=None):
        device = check_device(device, "ProgressValue")
        super().__init__()
        config = config or ProgressValueConfig()
        config.validate()
        self.config = config
        if config.input == "state":
            self.encoder, features = nn.Identity(), config.state_dim
            self.in_keys = [STATE_KEY]
        elif config.encoder == "conv":
            self.encoder, features = conv_encoder(config.image_size)
            self.in_keys = [IMAGE_KEY]
        else:
            self.encoder, features = _resnet34_encoder(config.backbone_weights)
            self.in_keys = [IMAGE_KEY]
        self.out_keys = ["state_value"]
        self.head = nn.Sequential(
            nn.Linear(features, config.hidden), nn.ELU(), nn.Linear(config.hidden, 1)
        )
        if config.normalize_state:  # set by the trainer (set_state_normalization)
            self.register_buffer("state_shift", torch.zeros(config.state_dim))
            self.register_buffer("state_scale", torch.ones(config.state_dim))
        self.register_buffer("_mean", torch.tensor([0.485, 0.456, 0.406]).reshape(3, 1, 1))
        self.register_buffer("_std", torch.tensor([0.229, 0.224, 0.225]).reshape(3, 1, 1))
        if device is not None:
            self.to(device)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.config.encoder == "resnet34" and self.config.input == "image":
            self.encoder.eval()  # frozen: its batch-norm statistics stay ImageNet's
        return self

    @torch.no_grad()
    def set_state_normalization(self, states: torch.Tensor, min_scale: float = 1e-3) -> None:
        """Standardise by the mean and std (at least ``min_scale``) of ``states`` ``[N, D]``
        (``normalize_state`` only)."""
        if not self.config.normalize_state:
            raise ValueError("this value was built without normalize_state")
        states = states.reshape(-1, self.config.state_dim).float()
        self.state_shift.copy_(states.mean(0))
        self.state_scale.copy_(states.std(0).clamp_min(min_scale))

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """``phi(obs)`` for ``[N, ...]`` observations."""
        if self.config.input == "state":
            if self.config.normalize_state:
                return (obs.float() - self.state_shift) / self.state_scale
            return obs.float()
        image = image_as_float(obs)  # uint8, or float in [0, 1] (ToTensorImage)
        if self.config.encoder == "resnet34":
            image = nn.functional.interpolate(image, size=224, mode="bilinear")
            image = (image - self._mean) / self._std
        return self.encoder(image)

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        tail = 1 if self.config.input == "state" else 3
        batch = obs.shape[: obs.dim() - tail]
        flat = obs.reshape(-1, *obs.shape[obs.dim() - tail :])
        return self.head(self.features(flat)).reshape(*batch, 1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.in_keys[0])
        tensordict.set("state_value", torch.sigmoid(self.logits(obs)))
        return tensordict
