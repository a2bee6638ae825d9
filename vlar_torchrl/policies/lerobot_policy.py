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

The module is this file; reading the folder is :mod:`~vlar_torchrl.policies.lerobot_folder`,
mapping tensordict entries to the policy's inputs :mod:`~vlar_torchrl.policies.lerobot_inputs`
and the per-env queues :mod:`~vlar_torchrl.policies.lerobot_queue` (their names are
importable from here too).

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

from vlar_torchrl.checks import check_device
from vlar_torchrl.search.counter_rng import normal, stream_key

from .lerobot_folder import (
    CONFIG_NAME,
    POSTPROCESSOR_NAME,
    PREPROCESSOR_NAME,
    WEIGHTS_NAME,
    as_key,
    check_env,
    default_inputs,
    load_weights_strictly,
    read_config,
    resolve_pretrained_folder,
)
from .lerobot_inputs import action_bounds, clip, lerobot_batch, read_inputs, read_tasks
from .lerobot_queue import episode_start, queue_keys, read_queue, shift_history, write_queue

__all__ = [
    "CONFIG_NAME",
    "POSTPROCESSOR_NAME",
    "PREPROCESSOR_NAME",
    "STATELESS_CHUNK_TYPES",
    "WEIGHTS_NAME",
    "LeRobotPolicy",
    "resolve_pretrained_folder",
]

#: chunk predictors that read only the batch they are given (no history filled by
#: ``select_action``); ``diffusion`` has its own path below. ACT is tested here; the VLA
#: family needs files from the model hub and cannot be built on these machines.
STATELESS_CHUNK_TYPES = frozenset(
    {"act", "pi0", "pi05", "pi0_fast", "smolvla", "groot", "xvla", "wall_x"}
)
#: a salt so that noise streams differ from the reasoner's search streams
_NOISE_SALT = 0x1E5B07


def _check_supported(cfg, name: str) -> None:
    """Refuse a policy whose chunks depend on state that one batch shares."""
    if cfg.type != "diffusion" and cfg.type not in STATELESS_CHUNK_TYPES:
        raise ValueError(
            f"{name} is a {cfg.type!r} policy, whose chunk prediction reads an internal "
            "history filled by select_action; LeRobotPolicy runs 'diffusion' and the "
            f"stateless chunk predictors ({', '.join(sorted(STATELESS_CHUNK_TYPES))})"
        )
    if getattr(cfg, "temporal_ensemble_coeff", None) is not None:
        raise ValueError(
            f"{name} uses ACT's temporal ensembling (temporal_ensemble_coeff="
            f"{cfg.temporal_ensemble_coeff}), whose ensembler is shared by the whole batch; "
            "retrain or edit config.json with temporal_ensemble_coeff null"
        )


def _checked_inputs(features: dict, inputs: Mapping[str, NestedKey], name: str) -> dict:
    """``inputs`` as a dict, refused unless it maps exactly the policy's input features."""
    inputs = dict(inputs)
    unknown = sorted(set(inputs) - set(features))
    unmapped = sorted(set(features) - set(inputs))
    if unknown or unmapped:
        raise ValueError(
            f"{name} reads the features {sorted(features)}; "
            + (f"no tensordict key is given for {unmapped}" if unmapped else "")
            + ("; " if unknown and unmapped else "")
            + (f"{unknown} are not among them" if unknown else "")
            + " (map each feature to a key with inputs={feature: key})"
        )
    return inputs


def _action_steps(cfg, n_action_steps: int | None, n_obs_steps: int, name: str) -> int:
    """K, the actions executed per chunk (default: the policy's), checked against what one
    prediction holds."""
    k = int(n_action_steps if n_action_steps is not None else getattr(cfg, "n_action_steps", 1))
    if cfg.type == "diffusion":
        limit, what = cfg.horizon - n_obs_steps + 1, "horizon - n_obs_steps + 1"
    else:
        limit = int(getattr(cfg, "chunk_size", None) or getattr(cfg, "n_action_steps", k))
        what = "chunk_size"
    if not 1 <= k <= limit:
        raise ValueError(f"n_action_steps={k} is out of range for {name}: 1 to {what} = {limit}")
    return k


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
        _check_supported(cfg, name)
        self.features = dict(cfg.input_features)
        self.inputs = inputs = _checked_inputs(self.features, inputs, name)
        self.n_obs_steps = int(getattr(cfg, "n_obs_steps", 1) or 1)
        self.action_dim = int(cfg.output_features["action"].shape[0])
        k = _action_steps(cfg, n_action_steps, self.n_obs_steps, name)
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
        low, high = action_bounds(action_spec, self.action_dim)
        self.register_buffer("_low", low, persistent=False)
        self.register_buffer("_high", high, persistent=False)
        self.in_keys = list(dict.fromkeys(inputs.values())) + (
            [instruction_key] if instruction_key is not None else []
        )
        if self.chunk_output:
            self.out_keys = [action_key, chunk_key]
        else:
            self.out_keys = [action_key] + queue_keys(self.features, self.n_obs_steps)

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

        device = check_device(device, f"the LeRobot policy {str(path)!r}")
        folder = resolve_pretrained_folder(path)
        for name in (WEIGHTS_NAME, PREPROCESSOR_NAME, POSTPROCESSOR_NAME):
            if not (folder / name).is_file():
                raise FileNotFoundError(
                    f"{folder} has no {name}: not a complete LeRobot policy folder (lerobot-train "
                    "saves the weights and both processors in pretrained_model/)"
                )
        cfg = read_config(folder)
        device = str(torch.device(device))
        cfg.device = device
        if hasattr(cfg, "pretrained_backbone_weights"):
            cfg.pretrained_backbone_weights = None  # the checkpoint holds them; never download
        policy = get_policy_class(cfg.type)(cfg)
        load_weights_strictly(policy, folder, device)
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
        kwargs = {k: as_key(v) if k.endswith("_key") else v for k, v in kwargs.items()}
        inputs = {f: as_key(k) for f, k in (inputs or {}).items()}
        mapping = default_inputs(cfg, folder, as_key(image_key), as_key(state_key), inputs)
        if env is not None:
            check_env(cfg, folder, env, mapping)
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

    def _episodes(self, td: TensorDictBase) -> torch.Tensor:
        n = td.batch_size[0]
        if self.episode_key in td.keys(True, True):
            return td.get(self.episode_key).reshape(n, -1)[:, 0].long().cpu()
        return torch.zeros(n, dtype=torch.long)

    def _predict(
        self,
        frames: dict[str, torch.Tensor],
        tasks: list[str] | None,
        episode: torch.Tensor,
        step: torch.Tensor,
    ) -> torch.Tensor:
        """Chunks ``[N, K, A]`` (unnormalised) from frames ``{feature: [N, n_obs, ...]}``."""
        n = episode.shape[0]
        device = self.device
        batch = lerobot_batch(frames, tasks, self.features, self.n_obs_steps, device)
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

    def _queue(self, td: TensorDictBase) -> TensorDictBase:
        n = td.batch_size[0]
        K = self.n_action_steps
        out_device = td.device if td.device is not None else self._low.device
        start = episode_start(td, self.init_key, self.step_key)
        frames = read_inputs(td, self.inputs, self.features, self.name)
        frames = {f: v.cpu() for f, v in frames.items()}
        actions, index, step = read_queue(td, K, self.action_dim, self.name)
        index[start] = K
        step[start] = 0
        history = shift_history(td, frames, start, self.n_obs_steps)
        need = index >= K
        if bool(need.any()):
            rows = need.nonzero().squeeze(1)
            tasks = read_tasks(td, self.instruction_key, n)
            chunk = self._predict(
                {f: h[rows] for f, h in history.items()},
                [tasks[i] for i in rows.tolist()] if tasks is not None else None,
                self._episodes(td)[rows],
                step[rows],
            )
            actions[rows] = chunk.cpu().to(actions.dtype)
            index[rows] = 0
        action = clip(actions[torch.arange(n), index], self._low, self._high)
        return write_queue(
            td, self.action_key, action, actions, index, step, history, self.n_obs_steps, out_device
        )

    def _chunks(self, td: TensorDictBase) -> TensorDictBase:
        n = td.batch_size[0]
        out_device = td.device if td.device is not None else self._low.device
        frames = read_inputs(td, self.inputs, self.features, self.name)
        frames = {
            f: v.unsqueeze(1).expand(n, self.n_obs_steps, *v.shape[1:]) for f, v in frames.items()
        }
        if self.step_key in td.keys(True, True):
            step = td.get(self.step_key).reshape(n, -1)[:, 0].long().cpu()
        else:
            step = torch.zeros(n, dtype=torch.long)
        tasks = read_tasks(td, self.instruction_key, n)
        chunk = clip(self._predict(frames, tasks, self._episodes(td), step), self._low, self._high)
        out = td.empty()
        out.set(self.chunk_key, chunk.to(out_device))
        out.set(self.action_key, chunk[:, 0].to(out_device))
        return out
