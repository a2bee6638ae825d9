"""A LeRobot ``PreTrainedPolicy`` (ACT, Diffusion, ...) as a TensorDict module on our keys.

:meth:`LeRobotPolicy.from_pretrained` loads the ``pretrained_model`` folder that LeRobot's
trainer writes (``config.json``, ``model.safetensors``, the saved pre- and
post-processors) with LeRobot's own factories, and refuses one whose weights do not
match the model. The module reads ``("observation", "image")`` (uint8), ``("observation",
"state")`` and ``"language_instruction"``, feeds them to the policy through its
processors (normalisation included) and writes ``"action"``.

LeRobot's ``select_action`` keeps one action queue (and, for Diffusion, one observation
history) for the whole batch, which is wrong when batched envs start episodes at
different times. Here every env has its own queue and history, kept in the TensorDict
under ``("lerobot", ...)`` so rollouts and collectors carry them, restarted where an
episode starts; chunks are predicted in one batched call for the envs that need one.

Examples:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from lerobot.configs.types import FeatureType, PolicyFeature
    >>> from lerobot.policies.act.configuration_act import ACTConfig
    >>> from lerobot.policies.act.modeling_act import ACTPolicy
    >>> from lerobot.policies.factory import make_pre_post_processors
    >>> from vlar_torchrl.policies.lerobot_policy import LeRobotPolicy
    >>> cfg = ACTConfig(
    ...     input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
    ...                     "observation.state": PolicyFeature(FeatureType.STATE, (39,))},
    ...     output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
    ...     chunk_size=4, n_action_steps=4, dim_model=32, dim_feedforward=64, n_heads=2,
    ...     n_encoder_layers=1, n_vae_encoder_layers=1, pretrained_backbone_weights=None)
    >>> folder = tempfile.mkdtemp()
    >>> ACTPolicy(cfg).save_pretrained(folder)  # untrained weights, LeRobot's format
    >>> for processor in make_pre_post_processors(cfg):
    ...     processor.save_pretrained(folder)
    >>> policy = LeRobotPolicy.from_pretrained(folder)
    >>> td = TensorDict({("observation", "image"): torch.zeros(2, 3, 32, 32, dtype=torch.uint8),
    ...                  ("observation", "state"): torch.zeros(2, 39),
    ...                  "step_count": torch.zeros(2, 1, dtype=torch.long)}, batch_size=[2])
    >>> td = policy(td)
    >>> td["action"].shape, td["lerobot", "actions"].shape, td["lerobot", "action_index"].tolist()
    (torch.Size([2, 4]), torch.Size([2, 4, 4]), [1, 1])

    On an env: ``env.rollout(500, LeRobotPolicy.from_pretrained("runs/act", env=env))``, or
    ``vlar eval --policy lerobot --policy-args '{"path": "runs/act"}'``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data.vla import (
    ACTION_CHUNK_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
)

from vlar_torchrl.search.counter_rng import normal, stream_key

__all__ = ["LeRobotPolicy", "resolve_pretrained_folder"]

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
PREPROCESSOR_NAME = "policy_preprocessor.json"
POSTPROCESSOR_NAME = "policy_postprocessor.json"
_STATE = "lerobot"
#: chunk predictors that read only the batch they are given (no history filled by
#: ``select_action``); ``diffusion`` has its own path below. ACT is tested here; the VLA
#: family needs files from the model hub and cannot be built on these machines.
STATELESS_CHUNK_TYPES = frozenset(
    {"act", "pi0", "pi05", "pi0_fast", "smolvla", "groot", "xvla", "wall_x"}
)
#: a salt so that noise streams differ from the reasoner's search streams
_NOISE_SALT = 0x1E5B07


def resolve_pretrained_folder(path: str | Path) -> Path:
    """The LeRobot ``pretrained_model`` folder at ``path``: the folder itself, its
    ``pretrained_model/`` (a ``vlar train lerobot`` run) or its
    ``checkpoints/last/pretrained_model/`` (a ``lerobot-train`` output folder)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no LeRobot policy folder at {path}: it does not exist")
    if not path.is_dir():
        raise ValueError(f"{path} is a file; give the LeRobot policy folder (pretrained_model)")
    for folder in (path, path / "pretrained_model", path / "checkpoints/last/pretrained_model"):
        if (folder / CONFIG_NAME).is_file():
            return folder
    raise ValueError(
        f"{path} is not a LeRobot policy folder: it has no {CONFIG_NAME} (nor pretrained_model/ "
        "or checkpoints/last/pretrained_model/ with one); give the pretrained_model folder "
        "that lerobot-train or `vlar train lerobot` writes"
    )


def _read_config(folder: Path):
    """LeRobot's policy config of ``folder``, checked to name a policy type LeRobot knows."""
    from lerobot.configs.policies import PreTrainedConfig

    try:
        raw = json.loads((folder / CONFIG_NAME).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{folder / CONFIG_NAME} is not valid JSON ({err})")
    if not isinstance(raw, dict) or "type" not in raw:
        raise ValueError(
            f"{folder / CONFIG_NAME} is not a LeRobot policy config (no 'type' field); give "
            "the pretrained_model folder that lerobot-train writes"
        )
    known = PreTrainedConfig.get_known_choices()
    if raw["type"] not in known:
        raise ValueError(
            f"{folder} holds a policy of type {raw['type']!r}, which LeRobot does not know "
            f"(known: {', '.join(sorted(known))})"
        )
    try:
        return PreTrainedConfig.from_pretrained(folder)
    except Exception as err:  # draccus reports a bad field with its own error types
        raise ValueError(f"cannot read the LeRobot policy config {folder / CONFIG_NAME}: {err}")


def _load_weights_strictly(policy: torch.nn.Module, folder: Path, device: str) -> None:
    """Load ``model.safetensors`` into ``policy``; raise unless every parameter and buffer
    matched (LeRobot's own loader only prints the names it could not load)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_model

    path = folder / WEIGHTS_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{folder} has no {WEIGHTS_NAME}: the policy's weights are missing")
    try:
        missing, unexpected = load_model(policy, str(path), strict=False, device=str(device))
    except SafetensorError as err:
        raise ValueError(f"{path} is not a readable safetensors file (corrupt or truncated: {err})")
    except RuntimeError as err:  # shape mismatches
        raise ValueError(f"the weights in {path} do not fit the policy its config describes: {err}")
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing {sorted(missing)}")
        if unexpected:
            parts.append(f"unexpected {sorted(unexpected)}")
        raise ValueError(
            f"the weights in {path} did not load into the {type(policy).__name__} its config "
            f"describes: {'; '.join(parts)}. The folder is corrupt or from another model"
        )


class LeRobotPolicy(TensorDictModuleBase):
    """A LeRobot policy on TorchRL VLA keys, with one action queue per env.

    Each call writes ``"action"`` ``[*B, A]``. In the default *queue* mode it executes
    ``n_action_steps`` actions of every predicted chunk, as LeRobot's ``select_action``
    does on one env, but per env: ``("lerobot", "actions")`` ``[*B, K, A]`` is the chunk
    being executed, ``("lerobot", "action_index")`` the next action in it (``K``: a new
    chunk is due), ``("lerobot", "step")`` the steps taken this episode, and, for a policy
    with an observation history (Diffusion, ``n_obs_steps > 1``), ``("lerobot",
    "history", FEATURE)`` ``[*B, n_obs_steps, ...]`` its last raw inputs. They restart
    where an episode starts: where ``init_key`` (``"is_init"``, from
    ``torchrl.envs.InitTracker``) is set, or else where ``step_key`` (``"step_count"``) is
    0, or when the tensordict carries no ``("lerobot", ...)`` entries yet.

    With ``chunk_output=True`` every call instead predicts a fresh chunk for every env and
    writes it as ``("vla_action", "chunk")`` ``[*B, K, A]``, its first action as
    ``"action"``, and keeps no state: for a consumer that executes chunks itself
    (:class:`~vlar_torchrl.reasoner.VLAReasoner` with ``chunk_size=K``). A Diffusion
    policy then sees the current frame repeated ``n_obs_steps`` times (as at an episode
    start), since the consumer calls it only once per chunk.

    Diffusion's noise is a counter-based normal keyed by ``(seed, episode_key value,
    step)`` per env, and DDPM's per-step noise comes from one generator per env seeded by
    the same key, so the same seed gives the same actions whatever batch an episode runs
    in. Other sampling policies draw from a forked global RNG seeded by ``seed`` and the
    batch's first key: deterministic, but batch-dependent (ACT samples nothing).

    Args:
        policy: a LeRobot ``PreTrainedPolicy`` (in eval mode).
        preprocessor, postprocessor: its processors (``make_pre_post_processors``).
        inputs: ``{LeRobot input feature: tensordict key}`` for every input feature of the
            policy (images are uint8 ``[*B, 3, H, W]`` in the tensordict, or floats in
            [0, 1]).
        instruction_key: the instruction (LeRobot's ``"task"``); ``None`` to not pass one.
        n_action_steps: K, actions executed per chunk (default: the policy's).
        chunk_output: write chunks instead of executing a queue (see above).
        seed: seed of the sampling noise.
        action_spec: bounds to clip actions to (``None``: no clipping).
        name: a label for error messages (the folder).
        action_key, chunk_key, init_key, step_key, episode_key: keys (see above).
    """

    def __init__(
        self,
        policy,
        preprocessor,
        postprocessor,
        inputs: Mapping[str, NestedKey],
        *,
        instruction_key: NestedKey | None = INSTRUCTION_KEY,
        n_action_steps: int | None = None,
        chunk_output: bool = False,
        seed: int = 0,
        action_spec=None,
        name: str = "the LeRobot policy",
        action_key: NestedKey = ACTION_KEY,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        init_key: NestedKey = "is_init",
        step_key: NestedKey = "step_count",
        episode_key: NestedKey = "episode_seed",
    ):
        super().__init__()
        cfg = policy.config
        self.policy = policy
        self.preprocessor = preprocessor
        self.postprocessor = postprocessor
        self.name = name
        self.type = cfg.type
        if self.type != "diffusion" and self.type not in STATELESS_CHUNK_TYPES:
            raise ValueError(
                f"{name} is a {self.type!r} policy, whose chunk prediction reads an internal "
                "history filled by select_action; LeRobotPolicy runs 'diffusion' and the "
                f"stateless chunk predictors ({', '.join(sorted(STATELESS_CHUNK_TYPES))})"
            )
        if getattr(cfg, "temporal_ensemble_coeff", None) is not None:
            raise ValueError(
                f"{name} uses ACT's temporal ensembling (temporal_ensemble_coeff="
                f"{cfg.temporal_ensemble_coeff}), whose ensembler is shared by the whole batch; "
                "retrain or edit config.json with temporal_ensemble_coeff null"
            )
        self.features = dict(cfg.input_features)
        inputs = dict(inputs)
        unknown = sorted(set(inputs) - set(self.features))
        unmapped = sorted(set(self.features) - set(inputs))
        if unknown or unmapped:
            raise ValueError(
                f"{name} reads the features {sorted(self.features)}; "
                + (f"no tensordict key is given for {unmapped}" if unmapped else "")
                + ("; " if unknown and unmapped else "")
                + (f"{unknown} are not among them" if unknown else "")
                + " (map each feature to a key with inputs={feature: key})"
            )
        self.inputs = inputs
        self.n_obs_steps = int(getattr(cfg, "n_obs_steps", 1) or 1)
        self.action_dim = int(cfg.output_features["action"].shape[0])
        k = int(n_action_steps if n_action_steps is not None else getattr(cfg, "n_action_steps", 1))
        if self.type == "diffusion":
            limit, what = cfg.horizon - self.n_obs_steps + 1, "horizon - n_obs_steps + 1"
        else:
            limit = int(getattr(cfg, "chunk_size", None) or getattr(cfg, "n_action_steps", k))
            what = "chunk_size"
        if not 1 <= k <= limit:
            raise ValueError(
                f"n_action_steps={k} is out of range for {name}: 1 to {what} = {limit}"
            )
        # LeRobot's own select_action then executes the same K (and checks use it)
        cfg.n_action_steps = k
        policy.reset()
        self.n_action_steps = k
        self.chunk_output = bool(chunk_output)
        self.seed = int(seed)
        self.instruction_key = instruction_key
        self.action_key = action_key
        self.chunk_key = chunk_key
        self.init_key = init_key
        self.step_key = step_key
        self.episode_key = episode_key
        low, high = _bounds(action_spec, self.action_dim)
        self.register_buffer("_low", low, persistent=False)
        self.register_buffer("_high", high, persistent=False)
        self.in_keys = list(dict.fromkeys(inputs.values())) + (
            [instruction_key] if instruction_key is not None else []
        )
        if self.chunk_output:
            self.out_keys = [action_key, chunk_key]
        else:
            state = [(_STATE, "actions"), (_STATE, "action_index"), (_STATE, "step")]
            if self.n_obs_steps > 1:
                state += [(_STATE, "history", f) for f in self.features]
            self.out_keys = [action_key] + state

    # ---------------------------------------------------------------- loading
    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        *,
        device: str | torch.device = "cpu",
        env=None,
        image_key: NestedKey = IMAGE_KEY,
        state_key: NestedKey = STATE_KEY,
        inputs: Mapping[str, NestedKey] | None = None,
        **kwargs,
    ) -> LeRobotPolicy:
        """Load a LeRobot policy folder (see :func:`resolve_pretrained_folder`).

        The policy class comes from the config's ``type`` (LeRobot's ``get_policy_class``),
        the processors from ``make_pre_post_processors(cfg, pretrained_path=folder)``; the
        weights load strictly (every tensor, no other). ``image_key`` feeds the policy's
        one image feature and ``state_key`` its ``observation.state``; ``inputs`` maps
        features explicitly (several cameras, ``observation.environment_state``). With an
        ``env``, its image and state shapes are checked against the policy's and actions
        are clipped to its action spec. ``kwargs`` go to :class:`LeRobotPolicy`.
        """
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        folder = resolve_pretrained_folder(path)
        for name in (WEIGHTS_NAME, PREPROCESSOR_NAME, POSTPROCESSOR_NAME):
            if not (folder / name).is_file():
                raise FileNotFoundError(
                    f"{folder} has no {name}: not a complete LeRobot policy folder (lerobot-train "
                    "saves the weights and both processors in pretrained_model/)"
                )
        cfg = _read_config(folder)
        device = str(torch.device(device))
        cfg.device = device
        if hasattr(cfg, "pretrained_backbone_weights"):
            cfg.pretrained_backbone_weights = None  # the checkpoint holds them; never download
        policy = get_policy_class(cfg.type)(cfg)
        _load_weights_strictly(policy, folder, device)
        policy.to(device)
        policy.eval()
        try:
            preprocessor, postprocessor = make_pre_post_processors(
                cfg,
                pretrained_path=str(folder),
                preprocessor_overrides={"device_processor": {"device": device}},
            )
        except Exception as err:
            raise ValueError(f"cannot load the processors saved in {folder}: {err}")
        # keys may come from JSON (--policy-args) as lists
        kwargs = {k: _as_key(v) if k.endswith("_key") else v for k, v in kwargs.items()}
        inputs = {f: _as_key(k) for f, k in (inputs or {}).items()}
        mapping = _default_inputs(cfg, folder, _as_key(image_key), _as_key(state_key), inputs)
        if env is not None:
            _check_env(cfg, folder, env, mapping)
            kwargs.setdefault("action_spec", env.action_spec)
        return cls(policy, preprocessor, postprocessor, mapping, name=str(folder), **kwargs)

    def extra_repr(self) -> str:
        return (
            f"type={self.type!r}, n_action_steps={self.n_action_steps}, "
            f"n_obs_steps={self.n_obs_steps}, chunk_output={self.chunk_output}, seed={self.seed}"
        )

    @property
    def device(self) -> torch.device:
        return next(self.policy.parameters()).device

    # ---------------------------------------------------------------- forward
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) else tensordict.unsqueeze(0)
        out = self._chunks(flat) if self.chunk_output else self._queue(flat)
        out = out.reshape(batch) if len(batch) else out.squeeze(0)
        tensordict.update(out)
        return tensordict

    def chunk_noise(self, episode: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        """The initial diffusion noise ``[N, horizon, A]`` of chunks predicted at ``step``
        of the episodes ``episode`` (``[N]`` int64 each): a pure function of
        ``(seed, episode, step)``."""
        keys = self._keys(episode, step)
        cfg = self.policy.config
        return normal(keys, (cfg.horizon, self.action_dim)).to(self.device)

    def _keys(self, episode: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        return stream_key(episode.long().cpu(), self.seed ^ _NOISE_SALT, step.long().cpu())

    def _episode_start(self, td: TensorDictBase) -> torch.Tensor:
        n = td.batch_size[0]
        keys = td.keys(True, True)
        if (_STATE, "action_index") not in keys:
            return torch.ones(n, dtype=torch.bool)
        if self.init_key in keys:
            return td.get(self.init_key).reshape(n, -1).any(-1).cpu()
        if self.step_key in keys:
            return (td.get(self.step_key).reshape(n, -1)[:, 0] == 0).cpu()
        raise KeyError(
            f"the action queues restart at each episode, but the tensordict has neither "
            f"{self.init_key!r} nor {self.step_key!r}: add torchrl.envs.InitTracker() (or "
            "StepCounter()) to the env"
        )

    def _episodes(self, td: TensorDictBase) -> torch.Tensor:
        n = td.batch_size[0]
        if self.episode_key in td.keys(True, True):
            return td.get(self.episode_key).reshape(n, -1)[:, 0].long().cpu()
        return torch.zeros(n, dtype=torch.long)

    def _read_inputs(self, td: TensorDictBase) -> dict[str, torch.Tensor]:
        """The raw inputs ``{feature: [N, ...]}``, checked against the policy's features."""
        n = td.batch_size[0]
        out = {}
        for feature, key in self.inputs.items():
            if key not in td.keys(True, True):
                raise KeyError(
                    f"{self.name} reads {feature} from {key!r}, which is not in the input"
                )
            value = td.get(key)
            shape = tuple(self.features[feature].shape)
            if tuple(value.shape[1:]) != shape:
                raise ValueError(
                    f"{self.name} expects {feature} of shape {list(shape)} per env, but {key!r} "
                    f"has {list(value.shape[1:])}"
                    + (
                        f": render {shape[-1]} px images (--env.image-size {shape[-1]})"
                        if len(shape) == 3
                        else ""
                    )
                )
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise ValueError(f"{key!r} has non-finite values (NaN or inf)")
            out[feature] = value.reshape(n, *shape)
        return out

    def _tasks(self, td: TensorDictBase, n: int) -> list[str] | None:
        if self.instruction_key is None:
            return None
        value = td.get(self.instruction_key, None)
        if value is None:
            return None
        if isinstance(value, str):
            return [value] * n
        value = value.tolist() if hasattr(value, "tolist") else list(value)
        flat = list(_flatten(value))
        if len(flat) == 1 and n != 1:
            flat = flat * n
        return flat

    def _predict(
        self,
        frames: dict[str, torch.Tensor],
        tasks: list[str] | None,
        episode: torch.Tensor,
        step: torch.Tensor,
    ) -> torch.Tensor:
        """Chunks ``[N, K, A]`` (unnormalised) from frames ``{feature: [N, n_obs, ...]}``."""
        n, n_obs = episode.shape[0], self.n_obs_steps
        device = self.device
        batch = {}
        for feature, value in frames.items():
            value = value.reshape(n * n_obs, *value.shape[2:]).to(device)
            if self.features[feature].type.value == "VISUAL" and not value.is_floating_point():
                value = value.float() / 255.0
            batch[feature] = value.float() if not value.is_floating_point() else value
        if tasks is not None:
            batch["task"] = [t for t in tasks for _ in range(n_obs)]
        batch = self.preprocessor(batch)
        keys = self._keys(episode, step)
        devices = list(range(torch.cuda.device_count())) if device.type == "cuda" else []
        # Sampling policies draw noise from torch's global RNG (LeRobot's
        # conditional_sample and the DDPM step call randn without a generator), so the
        # same seed would not give the same actions and the caller's RNG would advance.
        # Fork it and seed it from our key, so the call is deterministic and leaves the
        # caller's RNG alone; Diffusion gets explicit per-env noise on top (below), so its
        # actions do not depend on which other envs share the batch either.
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(int(keys[0]))
            if self.type == "diffusion":
                chunk = self._diffusion_chunk(batch, n, keys)
            else:
                chunk = self.policy.predict_action_chunk(batch)[:, : self.n_action_steps]
        return self.postprocessor(chunk).reshape(n, self.n_action_steps, self.action_dim)

    def _diffusion_chunk(self, batch: dict, n: int, keys: torch.Tensor) -> torch.Tensor:
        """LeRobot's ``DiffusionModel.generate_actions`` on our per-env history, with our
        noise: the same stacking as ``DiffusionPolicy.select_action`` and its queues."""
        from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

        cfg = self.policy.config
        n_obs = self.n_obs_steps
        model = self.policy.diffusion
        stacked = {OBS_STATE: batch[OBS_STATE].reshape(n, n_obs, -1)}
        if cfg.image_features:
            images = torch.stack([batch[f] for f in cfg.image_features], dim=-4)
            stacked[OBS_IMAGES] = images.reshape(n, n_obs, *images.shape[1:])
        if cfg.env_state_feature:
            stacked[OBS_ENV_STATE] = batch[OBS_ENV_STATE].reshape(n, n_obs, -1)
        noise = normal(keys, (cfg.horizon, self.action_dim)).to(self.device)
        # DDPM adds fresh noise at every denoising step; diffusers draws it per sample from
        # a list of generators, one per env here, seeded by that env's key (DDIM with
        # LeRobot's eta = 0 draws none).
        generators = [
            torch.Generator(device=self.device).manual_seed(int(k) ^ _NOISE_SALT)
            for k in keys.tolist()
        ]
        global_cond = model._prepare_global_conditioning(stacked)
        sample = model.conditional_sample(
            n, global_cond=global_cond, generator=generators, noise=noise
        )
        start = n_obs - 1
        return sample[:, start : start + self.n_action_steps]

    def _clip(self, action: torch.Tensor) -> torch.Tensor:
        low, high = self._low.to(action.device), self._high.to(action.device)
        return torch.maximum(torch.minimum(action, high), low)

    def _queue(self, td: TensorDictBase) -> TensorDictBase:
        n = td.batch_size[0]
        K, n_obs = self.n_action_steps, self.n_obs_steps
        out_device = td.device if td.device is not None else self._low.device
        start = self._episode_start(td)
        frames = {f: v.cpu() for f, v in self._read_inputs(td).items()}
        if (_STATE, "action_index") in td.keys(True, True):
            actions = td.get((_STATE, "actions")).clone().cpu()
            index = td.get((_STATE, "action_index")).clone().cpu()
            step = td.get((_STATE, "step")).clone().cpu()
            if tuple(actions.shape[1:]) != (K, self.action_dim):
                raise ValueError(
                    f"the tensordict carries action queues of shape {list(actions.shape[1:])} "
                    f"but {self.name} executes {K} actions of {self.action_dim} per chunk: "
                    "another LeRobotPolicy's state; drop the ('lerobot', ...) entries"
                )
        else:
            actions = torch.zeros(n, K, self.action_dim)
            index = torch.full((n,), K, dtype=torch.long)
            step = torch.zeros(n, dtype=torch.long)
        index[start] = K
        step[start] = 0
        history = {}
        for feature, value in frames.items():
            fresh = value.unsqueeze(1).expand(n, n_obs, *value.shape[1:])
            key = (_STATE, "history", feature)
            if n_obs > 1 and key in td.keys(True, True):
                past = td.get(key).cpu()
                shifted = torch.cat([past[:, 1:], value.unsqueeze(1)], 1)
                # an episode's first frame fills its whole history (as LeRobot's queues)
                fresh = torch.where(start.reshape(n, *[1] * (fresh.dim() - 1)), fresh, shifted)
            history[feature] = fresh.contiguous()
        need = index >= K
        if bool(need.any()):
            rows = need.nonzero().squeeze(1)
            tasks = self._tasks(td, n)
            chunk = self._predict(
                {f: h[rows] for f, h in history.items()},
                [tasks[i] for i in rows.tolist()] if tasks is not None else None,
                self._episodes(td)[rows],
                step[rows],
            )
            actions[rows] = chunk.cpu().to(actions.dtype)
            index[rows] = 0
        action = self._clip(actions[torch.arange(n), index])
        out = td.empty()
        out.set(self.action_key, action.to(out_device))
        out.set((_STATE, "actions"), actions.to(out_device))
        out.set((_STATE, "action_index"), (index + 1).to(out_device))
        out.set((_STATE, "step"), (step + 1).to(out_device))
        if n_obs > 1:
            for feature, value in history.items():
                out.set((_STATE, "history", feature), value.to(out_device))
        return out

    def _chunks(self, td: TensorDictBase) -> TensorDictBase:
        n = td.batch_size[0]
        out_device = td.device if td.device is not None else self._low.device
        frames = self._read_inputs(td)
        frames = {
            f: v.unsqueeze(1).expand(n, self.n_obs_steps, *v.shape[1:]) for f, v in frames.items()
        }
        if self.step_key in td.keys(True, True):
            step = td.get(self.step_key).reshape(n, -1)[:, 0].long().cpu()
        else:
            step = torch.zeros(n, dtype=torch.long)
        chunk = self._clip(self._predict(frames, self._tasks(td, n), self._episodes(td), step))
        out = td.empty()
        out.set(self.chunk_key, chunk.to(out_device))
        out.set(self.action_key, chunk[:, 0].to(out_device))
        return out


def _as_key(key):
    return tuple(key) if isinstance(key, list) else key


def _flatten(value):
    for item in value:
        if isinstance(item, (list, tuple)):
            yield from _flatten(item)
        else:
            yield item


def _default_inputs(cfg, folder, image_key, state_key, inputs) -> dict[str, NestedKey]:
    """``{feature: key}`` for every input feature: ``inputs`` first, then the one image
    feature from ``image_key`` and ``observation.state`` from ``state_key``."""
    mapping = dict(inputs or {})
    images = [f for f in cfg.image_features if f not in mapping]
    if len(images) == 1:
        mapping[images[0]] = image_key
    elif len(images) > 1:
        raise ValueError(
            f"{folder} has the image features {sorted(cfg.image_features)}; say which key feeds "
            "each with inputs={feature: key} (our envs render one camera, ('observation', 'image'))"
        )
    if "observation.state" in cfg.input_features and "observation.state" not in mapping:
        mapping["observation.state"] = state_key
    missing = sorted(set(cfg.input_features) - set(mapping))
    if missing:
        raise ValueError(
            f"{folder} reads {missing}, which have no default key; map them with "
            "inputs={feature: key}"
        )
    return mapping


def _check_env(cfg, folder, env, mapping) -> None:
    """The env's observation shapes against the policy's features, and its action size."""
    spec = env.observation_spec
    batch = tuple(env.batch_size)
    for feature, key in mapping.items():
        want = tuple(cfg.input_features[feature].shape)
        if key not in spec.keys(True, True):
            hint = " (render images: --env.render)" if len(want) == 3 else ""
            raise ValueError(f"{folder} reads {feature} from {key!r}, which the env lacks{hint}")
        have = tuple(spec[key].shape)[len(batch) :]
        if have != want:
            extra = ""
            if len(want) == 3:
                extra = (
                    f"; the policy was trained on {want[-1]} px images: --env.image-size {want[-1]}"
                )
            raise ValueError(
                f"{folder} expects {feature} of shape {list(want)} but the env's {key!r} has "
                f"{list(have)}{extra}"
            )
    action = tuple(env.action_spec.shape)[len(batch) :]
    want = tuple(cfg.output_features["action"].shape)
    if action != want:
        raise ValueError(
            f"{folder} writes actions of shape {list(want)}; the env takes {list(action)}"
        )


def _bounds(spec, action_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    space = getattr(spec, "space", None) if spec is not None else None
    low = getattr(space, "low", None)
    high = getattr(space, "high", None)
    if low is None or high is None:
        inf = torch.full((action_dim,), math.inf)
        return -inf, inf
    return (
        low.detach().cpu().float().reshape(-1, action_dim)[0],
        high.detach().cpu().float().reshape(-1, action_dim)[0],
    )
