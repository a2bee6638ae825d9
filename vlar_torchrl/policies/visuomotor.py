"""A small language-conditioned visuomotor policy: the benchmark's "modest VLA".

It maps the camera image, the proprioceptive state and the instruction to a chunk of H
actions, in TorchRL's VLA key convention (:class:`torchrl.modules.vla.VLAWrapperBase`:
``("observation", "image")``, ``("observation", "state")``, ``"language_instruction"``
in; ``("vla_action", "chunk")`` out, keys changeable with ``set_keys``). It also writes
``"action"``, the chunk's first action, so it runs closed loop in any rollout; wrap it
in TorchRL's ``MultiStepActorWrapper`` to execute chunks open loop instead.

Compared with TorchRL's ``TinyVLA`` (same key convention), it normalises the state,
embeds the instruction from an exact vocabulary (the dataset's task strings, so two
tasks never share an embedding by a hash collision, and an unknown instruction is an
error rather than a silent guess), and has no lazy layers, so saved weights load
directly. Train it by behaviour cloning with ``vlar train policy``.

Examples:
    >>> import torch, tempfile
    >>> from tensordict import TensorDict
    >>> from vlar_torchrl.policies.visuomotor import VisuomotorConfig, VisuomotorPolicy
    >>> policy = VisuomotorPolicy(VisuomotorConfig(instructions=["Reach a goal position"],
    ...                                            image_size=32, chunk_size=4))
    >>> td = TensorDict({("observation", "image"): torch.zeros(2, 3, 32, 32, dtype=torch.uint8),
    ...                  ("observation", "state"): torch.zeros(2, 39),
    ...                  "language_instruction": "Reach a goal position"}, batch_size=[2])
    >>> out = policy(td)
    >>> out["vla_action", "chunk"].shape, out["action"].shape
    (torch.Size([2, 4, 4]), torch.Size([2, 4]))
    >>> folder = tempfile.mkdtemp() + "/policy"
    >>> policy.save_pretrained(folder)
    >>> again = VisuomotorPolicy.from_pretrained(folder)
    >>> torch.equal(again(td.clone())["action"], out["action"])
    True
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules.vla import VLAWrapperBase

from vlar_torchrl.checks import check_device, check_image, image_as_float
from vlar_torchrl.encoders import conv_encoder
from vlar_torchrl.pretrained import PretrainedMixin

__all__ = ["VisuomotorConfig", "VisuomotorPolicy"]


@dataclass
class VisuomotorConfig:
    """Architecture of a :class:`VisuomotorPolicy`.

    Attributes:
        instructions: the instructions it knows (the dataset's task strings), in
            embedding order; the trainer fills them in.
        image_size: side of the square camera image.
        state_dim: width of ``("observation", "state")``.
        action_dim: width of one action.
        chunk_size: H, actions predicted per call.
        use_image: read the image (``False``: a state-only policy).
        use_state: read the state.
        hidden: width of the fused trunk.
        text_dim: width of the instruction embedding.
    """

    instructions: list[str] = field(default_factory=list)
    image_size: int = 64
    state_dim: int = 39
    action_dim: int = 4
    chunk_size: int = 4
    use_image: bool = True
    use_state: bool = True
    hidden: int = 256
    text_dim: int = 32

    def validate(self) -> None:
        for name in ("image_size", "state_dim", "action_dim", "chunk_size", "hidden", "text_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (self.use_image or self.use_state):
            raise ValueError("the policy must read the image, the state or both")
        if len(set(self.instructions)) != len(self.instructions):
            raise ValueError("instructions must be distinct")


class VisuomotorNet(nn.Module):
    """The networks and the state normalisation (buffers set by the trainer)."""

    def __init__(self, config: VisuomotorConfig):
        super().__init__()
        config.validate()
        self.config = config
        width = config.hidden
        features = 0
        if config.use_image:
            conv, flat = conv_encoder(config.image_size)
            self.image = nn.Sequential(conv, nn.Linear(flat, width), nn.ELU())
            features += width
        if config.use_state:
            self.state = nn.Sequential(nn.Linear(config.state_dim, width // 2), nn.ELU())
            features += width // 2
        self.text = nn.Embedding(max(1, len(config.instructions)), config.text_dim)
        features += config.text_dim
        self.trunk = nn.Sequential(
            nn.Linear(features, width),
            nn.ELU(),
            nn.Linear(width, width),
            nn.ELU(),
            nn.Linear(width, config.chunk_size * config.action_dim),
        )
        self.register_buffer("state_mean", torch.zeros(config.state_dim))
        self.register_buffer("state_std", torch.ones(config.state_dim))

    def forward(self, image, state, instruction: torch.Tensor) -> torch.Tensor:
        """Raw (unclipped) chunks ``[N, H, A]`` of ``[N, 3, S, S]`` uint8 or [0, 1] float
        images, ``[N, state_dim]`` states and ``[N]`` instruction indices."""
        feats = []
        if self.config.use_image:
            image = image_as_float(image)
            feats.append(self.image(image))
        if self.config.use_state:
            feats.append(self.state((state.float() - self.state_mean) / self.state_std))
        feats.append(self.text(instruction))
        out = self.trunk(torch.cat(feats, -1))
        return out.reshape(-1, self.config.chunk_size, self.config.action_dim)


def _strings(value, n: int) -> list[str]:
    """The instruction of each of ``n`` rows (a string, a NonTensorStack, a list)."""
    if isinstance(value, str):
        return [value] * n
    data = value.tolist() if hasattr(value, "tolist") else value
    if isinstance(data, str):
        return [data] * n
    flat: list[str] = []

    def walk(item):
        if isinstance(item, (list, tuple)):
            for x in item:
                walk(x)
        else:
            flat.append(str(item))

    walk(data)
    if len(flat) == 1 and n != 1:
        flat = flat * n
    return flat


class VisuomotorPolicy(PretrainedMixin, VLAWrapperBase):
    """Image + state + instruction -> an H-action chunk, clipped to [-1, 1].

    Any leading batch shape. Writes ``("vla_action", "chunk")`` ``[*B, H, A]`` and
    ``"action"`` ``[*B, A]`` (its first action). The policy is deterministic.

    Args:
        config: the architecture (with the instruction vocabulary).
        device: where the parameters live.
    """

    pretrained_format = "vlar_torchrl.VisuomotorPolicy"
    pretrained_name = "VisuomotorPolicy"
    pretrained_hint = "train one with `vlar train policy`"
    config_class = VisuomotorConfig

    def __init__(self, config: VisuomotorConfig | None = None, *, device=None):
        device = check_device(device, "VisuomotorPolicy")
        config = config or VisuomotorConfig()
        config.validate()
        super().__init__(
            action_dim=config.action_dim,
            chunk_size=config.chunk_size,
            use_state=config.use_state,
            return_vla_action_container=False,
            device=device,
        )
        self.config = config
        self._update_keys()  # the inputs it reads follow the config (no image: no image key)
        self.net = VisuomotorNet(config)
        self._index = {text: i for i, text in enumerate(config.instructions)}
        if device is not None:
            self.to(device)

    def _update_keys(self) -> None:
        super()._update_keys()
        config = getattr(self, "config", None)  # None while TorchRL's __init__ runs
        if config is not None and not config.use_image:
            self.in_keys = [k for k in self.in_keys if k != self._tensor_keys.image]
        if self._tensor_keys.action not in self.out_keys:
            self.out_keys = [*self.out_keys, self._tensor_keys.action]

    def instruction_index(self, tensordict: TensorDictBase, n: int) -> torch.Tensor:
        strings = _strings(self._get_instruction(tensordict), n)
        try:
            index = [self._index[s] for s in strings]
        except KeyError as err:
            known = "; ".join(self.config.instructions) or "none"
            raise KeyError(
                f"instruction {err.args[0]!r} is not one the policy was trained on ({known}); "
                "train it on a dataset with this task"
            )
        return torch.tensor(index, dtype=torch.long, device=self.net.state_mean.device)

    def _predict(self, tensordict: TensorDictBase) -> torch.Tensor:
        cfg = self.config
        batch = tensordict.batch_size
        n = batch.numel()
        image = state = None
        if cfg.use_image:
            image = check_image(self._get_image(tensordict), str(self._tensor_keys.image))
            size = (3, cfg.image_size, cfg.image_size)
            if tuple(image.shape[-3:]) != size:
                raise ValueError(
                    f"{self._tensor_keys.image} must have shape [*batch, 3, {cfg.image_size}, "
                    f"{cfg.image_size}] (the policy's image size), got {tuple(image.shape)}"
                )
            image = image.reshape(n, *size)
        if cfg.use_state:
            state = self._get_state(tensordict)
            if state.shape[-1] != cfg.state_dim:
                raise ValueError(
                    f"{self._tensor_keys.state} must have {cfg.state_dim} values, got "
                    f"{tuple(state.shape)}"
                )
            state = state.reshape(n, cfg.state_dim)
        chunk = self.net(image, state, self.instruction_index(tensordict, n))
        return chunk.clamp(-1.0, 1.0).reshape(*batch, -1)

    def forward(self, tensordict: TensorDictBase, **kwargs) -> TensorDictBase:
        out = super().forward(tensordict, **kwargs)
        chunk = out.get(self._tensor_keys.action_chunk)
        out.set(self._tensor_keys.action, chunk[..., 0, :])
        return out

    # ------------------------------------------------------------ save / load
    # config.json and model.safetensors (the networks): vlar_torchrl.pretrained's layout.
    def _pretrained_module(self) -> VisuomotorNet:
        return self.net

    @classmethod
    def _new_for_loading(cls, config: VisuomotorConfig, device) -> VisuomotorPolicy:
        return cls(config).eval().to(device)  # a loaded policy acts: eval mode
