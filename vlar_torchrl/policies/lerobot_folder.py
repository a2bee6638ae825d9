"""Reading a LeRobot ``pretrained_model`` folder for :class:`~vlar_torchrl.policies.LeRobotPolicy`.

Finding the folder (a ``pretrained_model`` folder, a ``vlar train lerobot`` run or a
``lerobot-train`` output folder), reading and checking its config, loading its weights
strictly, mapping the policy's input features to tensordict keys, and checking an env's
observation and action shapes against them.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from vlar_torchrl.policies.lerobot_folder import resolve_pretrained_folder
    >>> run = Path(tempfile.mkdtemp())
    >>> (run / "pretrained_model").mkdir()
    >>> _ = (run / "pretrained_model" / "config.json").write_text("{}")
    >>> resolve_pretrained_folder(run).name
    'pretrained_model'
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from tensordict import NestedKey

__all__ = [
    "CONFIG_NAME",
    "POSTPROCESSOR_NAME",
    "PREPROCESSOR_NAME",
    "WEIGHTS_NAME",
    "as_key",
    "check_env",
    "default_inputs",
    "load_weights_strictly",
    "read_config",
    "resolve_pretrained_folder",
]

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
PREPROCESSOR_NAME = "policy_preprocessor.json"
POSTPROCESSOR_NAME = "policy_postprocessor.json"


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


def read_config(folder: Path):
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


def load_weights_strictly(policy: torch.nn.Module, folder: Path, device: str) -> None:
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


def as_key(key):
    """A nested key as TorchRL takes it (JSON gives ``--policy-args`` keys as lists)."""
    return tuple(key) if isinstance(key, list) else key


def default_inputs(cfg, folder, image_key, state_key, inputs) -> dict[str, NestedKey]:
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


def check_env(cfg, folder, env, mapping) -> None:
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
