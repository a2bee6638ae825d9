"""Load whichever learned world model a folder holds, by its ``config.json`` format.

Examples:
    >>> import tempfile
    >>> from vlar_torchrl.world_models import StateEnsembleWorldModel, load_world_model
    >>> folder = tempfile.mkdtemp() + "/wm"
    >>> StateEnsembleWorldModel().save_pretrained(folder)
    >>> type(load_world_model(folder)).__name__
    'StateEnsembleWorldModel'
"""

from __future__ import annotations

import json
from pathlib import Path

from torchrl.envs.model_based import ModelBasedEnvBase

from . import image_latent, state_ensemble

__all__ = ["WORLD_MODEL_FORMATS", "load_world_model"]

#: ``config.json``'s ``"format"`` of each saved world model, and its class
WORLD_MODEL_FORMATS = {
    state_ensemble._FORMAT: state_ensemble.StateEnsembleWorldModel,
    image_latent._FORMAT: image_latent.ImageWorldModel,
}


def load_world_model(path: str | Path, *, device="cpu") -> ModelBasedEnvBase:
    """The world model saved in ``path`` (``vlar train world-model`` or ``vlar train
    image-world-model``), through its class's ``from_pretrained`` (which checks the
    weights)."""
    path = Path(path)
    config = path / "config.json"
    if not config.is_file():
        raise FileNotFoundError(
            f"{path} holds no saved world model (no config.json); train one with `vlar train "
            "world-model` or `vlar train image-world-model`"
        )
    try:
        meta = json.loads(config.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{config} is corrupt: {err}")
    fmt = meta.get("format") if isinstance(meta, dict) else None
    if fmt not in WORLD_MODEL_FORMATS:
        raise ValueError(
            f"{path} does not hold a world model (format {fmt!r}; known: "
            f"{', '.join(sorted(WORLD_MODEL_FORMATS))})"
        )
    return WORLD_MODEL_FORMATS[fmt].from_pretrained(path, device=device)
