"""A learned image world model: encoder, latent dynamics and decoder of the next frame.

The paper's world model (eq. 3, ``s_{i+1} = W(a_i, s_i)``) predicts *visual* states, so
that an image value can score imagined futures. This one is a small action-conditioned
latent model on 64 px frames:

* **encoder** ``z = E(o)``: TorchRL's Dreamer ``ObsEncoder`` (four stride-2
  convolutions, made for 64 px frames), a linear map to the latent and a layer norm;
* **dynamics** ``z' = norm(z + f(z, a))``: an MLP of the latent and one action (or a
  chunk of H actions, flattened) predicting a residual;
* **decoder** ``o' = D(z', s' - s_root, o_root)``: TorchRL's Dreamer ``ObsDecoder``
  painting the frame from the latent and (with ``predict_state``) the predicted change
  of the state since the root, which ties the frame directly to the actions. By
  default (``decoder="warp"``) it also paints a flow field and a mask, and the frame is
  the mask's blend of the painted pixels and of the frame the imagination started
  from, warped by the flow (the static scene is copied, moving parts are moved, the
  network paints only what appears: the pixel advection of Finn et al., 2016,
  "Unsupervised learning for physical interaction through video prediction").
  ``"composite"`` blends the painted pixels over the unwarped first frame, ``"full"``
  paints the whole frame;
* heads: a success logit of the latent; optionally the next 39-d state as a
  residual of the current state, from the next latent, the state and the action (the
  root's state is the env's own, so imagined states start exact); and optionally
  (``progress_head``) a task-progress logit of the latent, the paper's reward head on
  the world model's tokens, read by
  :class:`~vlar_torchrl.values.LatentProgressValue` in place of a separate value
  network;
* optionally (``scene_decoder``) a second ``ObsDecoder`` painting the whole frame from
  the latent alone, a training loss only (the search never calls it). The warp decoder
  copies the static scene from the first frame and moves it with a flow read from the
  latent and the state change, so nothing makes the latent describe the scene; a head
  reading the latent (the progress head) needs it to, and this loss makes it.

The state of the env is ``("observation", "latent")`` plus the frame the search started
from, ``("observation", "context")`` (and, with ``predict_state``, its state
``("observation", "context_state")``); each ``step`` writes the next latent, the
decoded frame ``("observation", "image")`` uint8 ``[*, 3, H, W]`` (what an image
:class:`~vlar_torchrl.values.ProgressValue` reads), optionally ``("observation",
"state")``, ``"success"``, ``"reward"`` (the success probability) and the done flags.
``reset(td)`` encodes ``("observation", "image")`` of the given roots.

The latent is deterministic: Dreamer's RSSM keeps a stochastic state that needs its
posterior network, a KL term and long training to be useful, while a search only needs
one reproducible next state per branch, stored as one tensor per tree node.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from vlar_torchrl.world_models import ImageWorldModel, ImageWorldModelConfig
    >>> model = ImageWorldModel(ImageWorldModelConfig(latent_dim=16, channels=4, hidden=32))
    >>> roots = TensorDict({("observation", "image"): torch.zeros(2, 3, 64, 64,
    ...                     dtype=torch.uint8), ("observation", "state"): torch.zeros(2, 39)},
    ...                    batch_size=[2])
    >>> state = model.reset(roots)
    >>> state["observation", "latent"].shape
    torch.Size([2, 16])
    >>> td = state.unsqueeze(1).expand(2, 8).clone()
    >>> td["action"] = torch.zeros(2, 8, 4)
    >>> out = model.step(td)["next"]
    >>> out["observation", "image"].shape, out["observation", "image"].dtype
    (torch.Size([2, 8, 3, 64, 64]), torch.uint8)
    >>> out["success"].shape, out["observation", "state"].shape
    (torch.Size([2, 8, 1]), torch.Size([2, 8, 39]))
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.nn import functional as F
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules.models.model_based import ObsDecoder, ObsEncoder

from vlar_torchrl.checks import check_device
from vlar_torchrl.pretrained import PretrainedMixin

from .initial_states import SampledReset

__all__ = ["ImageLatentModel", "ImageWorldModel", "ImageWorldModelConfig"]

IMAGE = ("observation", "image")
CONTEXT = ("observation", "context")
CONTEXT_STATE = ("observation", "context_state")
LATENT = ("observation", "latent")
STATE = ("observation", "state")
#: the predicted success probability ``[..., 1]`` (the horizon search's ``success_margin``)
SUCCESS_PROBABILITY = "success_probability"
#: the side Dreamer's ObsEncoder / ObsDecoder work at; other sizes are resized to it
NET_SIZE = 64
DECODERS = ("warp", "composite", "full")
_OUT_CHANNELS = {"warp": 6, "composite": 4, "full": 3}  # rgb, mask, flow x and y


@dataclass
class ImageWorldModelConfig:
    """Architecture of an :class:`ImageWorldModel`.

    Attributes:
        image_size: side of the env's square frames (the networks work at 64 px; other
            sizes are resized on the way in and out).
        latent_dim: width of the latent state.
        channels: width of the first encoder layer (and last decoder layer); Dreamer's is 32.
        hidden: width of the dynamics MLP and of the heads.
        layers: hidden layers of the dynamics MLP.
        action_dim: width of one action.
        chunk_size: H, actions per step (``None``: one action per step).
        decoder: ``"warp"`` (painted pixels blended with the search's first frame warped
            by a predicted flow), ``"composite"`` (blended with that frame as it is) or
            ``"full"`` (the whole frame painted).
        max_flow: largest displacement of the warp, in pixels of the 64 px frame.
        predict_state: also predict ``("observation", "state")`` (then ``reset`` needs
            the roots' states).
        state_dim: width of the state.
        success_threshold: predicted success probability at which a branch ends.
        progress_head: add a head predicting task progress in [0, 1] from the latent
            (trained on the demonstrations' progress labels with the model).
        scene_decoder: add a decoder of the whole frame from the latent alone, trained
            with the model (``scene_weight``) so that the latent describes the scene.
    """

    image_size: int = 64
    latent_dim: int = 256
    channels: int = 32
    hidden: int = 512
    layers: int = 2
    action_dim: int = 4
    chunk_size: int | None = None
    decoder: str = "warp"
    max_flow: float = 8.0
    predict_state: bool = True
    state_dim: int = 39
    success_threshold: float = 0.5
    progress_head: bool = False
    scene_decoder: bool = False

    def validate(self) -> None:
        for name in ("latent_dim", "channels", "hidden", "layers", "action_dim", "state_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.image_size < 16:
            raise ValueError(f"image_size must be >= 16, got {self.image_size}")
        if self.chunk_size is not None and self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1 or None, got {self.chunk_size}")
        if not 0.0 < self.success_threshold < 1.0:
            raise ValueError(f"success_threshold must be in (0, 1), got {self.success_threshold}")
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {DECODERS}, got {self.decoder!r}")
        if not self.max_flow > 0:
            raise ValueError(f"max_flow must be > 0, got {self.max_flow}")

    @property
    def action_shape(self) -> tuple[int, ...]:
        if self.chunk_size is None:
            return (self.action_dim,)
        return (self.chunk_size, self.action_dim)

    @property
    def action_width(self) -> int:
        return self.action_dim * (self.chunk_size or 1)


def _mlp(fan_in: int, hidden: int, fan_out: int, layers: int = 1) -> nn.Sequential:
    dims = [fan_in] + [hidden] * layers
    modules: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        modules += [nn.Linear(a, b), nn.LayerNorm(b), nn.SiLU()]
    return nn.Sequential(*modules, nn.Linear(dims[-1], fan_out))


class ImageLatentModel(nn.Module):
    """The networks: encoder, residual latent dynamics, decoder; success, state and
    progress heads.

    Images go in and out as ``[N, 3, S, S]``: uint8 (or float in [0, 1]) in, float in
    [0, 1] out (unclamped while training, see :meth:`decode`). The state head's
    normalisation (buffers ``state_mean``, ``state_std`` of its input, ``delta_mean``,
    ``delta_std`` of its output) is set by the trainer.
    """

    def __init__(self, config: ImageWorldModelConfig):
        super().__init__()
        config.validate()
        self.config = config
        c, z = config.channels, config.latent_dim
        self.encoder = ObsEncoder(channels=c, num_layers=4, in_channels=3)
        self.to_latent = nn.Linear(c * 32, z)  # ObsEncoder leaves [8c, 2, 2] at 64 px
        decoder_in = z + (config.state_dim if config.predict_state else 0)
        self.decoder = ObsDecoder(
            channels=c,
            num_layers=4,
            latent_dim=decoder_in,
            out_channels=_OUT_CHANNELS[config.decoder],
        )
        last = self.decoder.decoder[-1]
        if config.decoder != "full":  # start close to copying the first frame
            last.bias.data[3] = -3.0  # mask: mostly the first frame
            last.weight.data[:, 4:] = 0.0  # no flow
            last.bias.data[4:] = 0.0
        self.register_buffer("grid", _identity_grid(NET_SIZE), persistent=False)
        self.dynamics = _mlp(z + config.action_width, config.hidden, z, config.layers)
        nn.init.zeros_(self.dynamics[-1].weight)  # starts as the identity (z' = z)
        nn.init.zeros_(self.dynamics[-1].bias)
        self.success_head = _mlp(z, config.hidden, 1)
        self.progress_head = _mlp(z, config.hidden, 1) if config.progress_head else None
        self.scene_decoder = None
        if config.scene_decoder:
            self.scene_decoder = ObsDecoder(channels=c, num_layers=4, latent_dim=z, out_channels=3)
        self.state_head = None
        if config.predict_state:
            fan_in = z + config.state_dim + config.action_width
            self.state_head = _mlp(fan_in, config.hidden, config.state_dim)
            nn.init.zeros_(self.state_head[-1].weight)  # starts as copying the state
            nn.init.zeros_(self.state_head[-1].bias)
        for name in ("state_mean", "delta_mean"):
            self.register_buffer(name, torch.zeros(config.state_dim))
        for name in ("state_std", "delta_std"):
            self.register_buffer(name, torch.ones(config.state_dim))

    @staticmethod
    def _norm(z: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(z, z.shape[-1:])

    def _to_float(self, image: torch.Tensor) -> torch.Tensor:
        return image.float() / 255.0 if not image.is_floating_point() else image.float()

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """Latents ``[N, Z]`` of frames ``[N, 3, S, S]``."""
        x = self._to_float(image)
        if x.shape[-1] != NET_SIZE:
            x = F.interpolate(x, size=NET_SIZE, mode="bilinear", antialias=True)
        return self._norm(self.to_latent(self.encoder(x - 0.5)))

    def transition(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Next latents ``[N, Z]`` of latents ``[N, Z]`` and flat actions ``[N, H * A]``."""
        return self._norm(latent + self.dynamics(torch.cat([latent, action], -1)))

    def decode(
        self,
        latent: torch.Tensor,
        context: torch.Tensor,
        state_change: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Frames ``[N, 3, S, S]`` (float, about [0, 1], not clamped) of latents ``[N, Z]``;
        ``context`` ``[N, 3, S, S]`` is the frame the imagination started from and
        ``state_change`` ``[N, S]`` (needed with ``predict_state``) the predicted state
        minus that frame's state."""
        cfg = self.config
        if cfg.predict_state:
            if state_change is None:
                raise ValueError("this model decodes from the state change: pass state_change")
            out = self.decoder(latent, state_change / self.delta_std)
        else:
            out = self.decoder(latent, latent[..., :0])
        if cfg.image_size != NET_SIZE:
            out = F.interpolate(out, size=cfg.image_size, mode="bilinear")
        rgb = out[:, :3] + 0.5
        if cfg.decoder == "full":
            return rgb
        mask = torch.sigmoid(out[:, 3:4])
        first = self._to_float(context)
        if cfg.decoder == "warp":
            # flow in 64 px pixels, bounded, as grid_sample's [-1, 1] coordinates
            flow = cfg.max_flow * torch.tanh(out[:, 4:6] / cfg.max_flow) * (2.0 / (NET_SIZE - 1))
            grid = self.grid if cfg.image_size == NET_SIZE else _identity_grid(cfg.image_size)
            grid = grid.to(flow) + flow.permute(0, 2, 3, 1)
            first = F.grid_sample(first, grid, padding_mode="border", align_corners=True)
        return mask * rgb + (1.0 - mask) * first

    def decode_scene(self, latent: torch.Tensor) -> torch.Tensor:
        """Frames ``[N, 3, S, S]`` (float, about [0, 1], not clamped) painted from latents
        ``[N, Z]`` alone (needs ``scene_decoder``)."""
        if self.scene_decoder is None:
            raise ValueError(
                "this model has no scene decoder (scene_decoder=False); train one with "
                "`vlar train image-world-model --model.scene-decoder`"
            )
        out = self.scene_decoder(latent, latent[..., :0]) + 0.5
        if self.config.image_size != NET_SIZE:
            out = F.interpolate(out, size=self.config.image_size, mode="bilinear")
        return out

    def success_logit(self, latent: torch.Tensor) -> torch.Tensor:
        """Success logits ``[N]``."""
        return self.success_head(latent).squeeze(-1)

    def progress_logit(self, latent: torch.Tensor) -> torch.Tensor:
        """Task-progress logits ``[N]`` of latents ``[N, Z]`` (needs ``progress_head``)."""
        if self.progress_head is None:
            raise ValueError(
                "this model has no progress head (progress_head=False); train one with "
                "`vlar train image-world-model --model.progress-head`"
            )
        return self.progress_head(latent).squeeze(-1)

    def next_state(
        self, next_latent: torch.Tensor, state: torch.Tensor, action: torch.Tensor
    ) -> torch.Tensor:
        """Next states ``[N, S]`` of the next latents ``[N, Z]``, the states ``[N, S]``
        and the flat actions ``[N, H * A]`` (needs ``predict_state``)."""
        if self.state_head is None:
            raise ValueError("this model does not predict the state (predict_state=False)")
        x = torch.cat([next_latent, (state - self.state_mean) / self.state_std, action], -1)
        return state + self.state_head(x) * self.delta_std + self.delta_mean

    @staticmethod
    def to_uint8(image: torch.Tensor) -> torch.Tensor:
        return (image.clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)


def _identity_grid(size: int) -> torch.Tensor:
    """``[1, size, size, 2]`` sampling grid of the identity warp (x, y in [-1, 1])."""
    line = torch.linspace(-1.0, 1.0, size)
    y, x = torch.meshgrid(line, line, indexing="ij")
    return torch.stack([x, y], -1).unsqueeze(0)


def _check_image(image: torch.Tensor, size: int, key) -> None:
    if image.dim() < 3 or tuple(image.shape[-3:]) != (3, size, size):
        raise ValueError(
            f"{key} must have shape [*batch, 3, {size}, {size}], got {tuple(image.shape)}; "
            f"render the env at image_size={size} or train a model on such frames"
        )


class _Transition(TensorDictModuleBase):
    def __init__(self, nets: ImageLatentModel):
        super().__init__()
        self.nets = nets
        cfg = nets.config
        self.in_keys = [LATENT, CONTEXT, "action"]
        self.in_keys += [STATE, CONTEXT_STATE] if cfg.predict_state else []
        self.out_keys = [LATENT, CONTEXT, IMAGE] + ([STATE] if cfg.predict_state else [])
        self.out_keys += ["success", SUCCESS_PROBABILITY, "reward", "done", "terminated"]
        self.out_keys += ["truncated"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        cfg = self.nets.config
        batch = td.batch_size
        latent = td.get(LATENT).reshape(-1, cfg.latent_dim).float()
        context = td.get(CONTEXT)
        _check_image(context, cfg.image_size, CONTEXT)
        context = context.reshape(-1, 3, cfg.image_size, cfg.image_size)
        action = td.get("action")
        if tuple(action.shape) != (*batch, *cfg.action_shape):
            raise ValueError(
                f"'action' must have shape [*batch, {', '.join(map(str, cfg.action_shape))}], "
                f"got {tuple(action.shape)}"
            )
        action = action.reshape(latent.shape[0], -1).float()
        nxt = self.nets.transition(latent, action)
        change = None
        if cfg.predict_state:
            state = td.get(STATE).reshape(-1, cfg.state_dim).float()
            state = self.nets.next_state(nxt, state, action)
            td.set(STATE, state.reshape(*batch, cfg.state_dim))
            change = state - td.get(CONTEXT_STATE).reshape(-1, cfg.state_dim).float()
        image = ImageLatentModel.to_uint8(self.nets.decode(nxt, context, change))
        p_success = torch.sigmoid(self.nets.success_logit(nxt))
        success = (p_success >= cfg.success_threshold).reshape(*batch, 1)
        td.set(LATENT, nxt.reshape(*batch, cfg.latent_dim))
        td.set(IMAGE, image.reshape(*batch, *image.shape[-3:]))
        td.set("success", success)
        td.set(SUCCESS_PROBABILITY, p_success.reshape(*batch, 1))
        td.set("reward", p_success.reshape(*batch, 1))
        td.set("done", success.clone())
        td.set("terminated", success.clone())
        td.set("truncated", torch.zeros_like(success))
        return td


class ImageWorldModel(SampledReset, PretrainedMixin, ModelBasedEnvBase):
    """A learned ``ModelBasedEnvBase`` imagining frames (eq. 3 on visual states).

    Batch size ``()``: it steps any ``[B, k]`` batch. ``"reward"`` is the predicted
    success probability (also under ``"success_probability"``, which the horizon search's
    ``success_margin`` reads); ``"success"`` and ``"done"`` are set above
    ``success_threshold``. Train it with ``vlar train image-world-model``; load it with
    :meth:`from_pretrained` (``config.json`` and ``model.safetensors``, the networks'
    weights, written by :meth:`save_pretrained`: :mod:`vlar_torchrl.pretrained`).

    ``reset(td)`` encodes the frames of ``td``; ``reset()`` without them draws them from
    ``initial_states`` (a TensorDict ``[N]`` of ``("observation", "image")``, with
    ``("observation", "state")`` for a model that predicts the state; also
    :meth:`set_initial_states` on a loaded model), seeded by ``set_seed``.
    """

    pretrained_format = "vlar_torchrl.ImageWorldModel"
    pretrained_name = "image world model"
    pretrained_hint = "train one with `vlar train image-world-model`"
    config_class = ImageWorldModelConfig

    def __init__(
        self, config: ImageWorldModelConfig | None = None, *, device="cpu", initial_states=None
    ):
        device = check_device(device, "ImageWorldModel")
        config = config or ImageWorldModelConfig()
        nets = ImageLatentModel(config)
        super().__init__(_Transition(nets), device=device, batch_size=torch.Size([]))
        self.config = config
        frame = (3, config.image_size, config.image_size)
        observation = {
            "latent": Unbounded(shape=(config.latent_dim,)),
            "context": Bounded(0, 255, shape=frame, dtype=torch.uint8),
            "image": Bounded(0, 255, shape=frame, dtype=torch.uint8),
        }
        if config.predict_state:
            observation["state"] = Unbounded(shape=(config.state_dim,))
            observation["context_state"] = Unbounded(shape=(config.state_dim,))
        self.observation_spec = Composite(
            observation=Composite(**observation),
            success=Categorical(2, shape=(1,), dtype=torch.bool),
            success_probability=Bounded(0.0, 1.0, shape=(1,)),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=config.action_shape)
        self.reward_spec = Unbounded(shape=(1,))
        flag = Categorical(2, shape=(1,), dtype=torch.bool)
        self.full_done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone())
        self.set_initial_states(initial_states)

    @property
    def networks(self) -> ImageLatentModel:
        return self.world_model.nets

    def _pretrained_module(self) -> ImageLatentModel:
        return self.networks

    def _reset(self, tensordict=None, **kwargs):
        tensordict = self._roots(
            tensordict, IMAGE, "the frames to start from under ('observation', 'image')"
        )
        cfg = self.config
        batch = tensordict.batch_size
        image = tensordict.get(IMAGE)
        _check_image(image, cfg.image_size, IMAGE)
        if image.dtype != torch.uint8:
            raise ValueError(f"{IMAGE} must be uint8 in [0, 255], got {image.dtype}")
        image = image.to(self.device)
        flat = image.reshape(-1, *image.shape[-3:])
        latent = self.networks.encode(flat)
        out = TensorDict({}, batch_size=batch, device=self.device)
        out.set(LATENT, latent.reshape(*batch, cfg.latent_dim))
        out.set(CONTEXT, image.clone())
        out.set(IMAGE, image.clone())
        if cfg.predict_state:
            if STATE not in tensordict.keys(True, True):
                raise KeyError(
                    "this ImageWorldModel predicts the state from the root's, so reset needs "
                    "('observation', 'state') beside the image (or a model trained with "
                    "predict_state=False)"
                )
            state = tensordict.get(STATE)
            if tuple(state.shape) != (*batch, cfg.state_dim):
                raise ValueError(
                    f"{STATE} must have shape [*batch, {cfg.state_dim}], got {tuple(state.shape)}"
                )
            out.set(STATE, state.to(self.device).float().clone())
            out.set(CONTEXT_STATE, out.get(STATE).clone())
        out.set("success", torch.zeros(*batch, 1, dtype=torch.bool, device=self.device))
        out.set(SUCCESS_PROBABILITY, torch.zeros(*batch, 1, device=self.device))
        out.update(self.full_done_spec.zero(batch))
        return out
