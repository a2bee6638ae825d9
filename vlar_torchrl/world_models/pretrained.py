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

from pathlib import Path

from torchrl.envs.model_based import ModelBasedEnvBase

from vlar_torchrl.pretrained import read_pretrained_config

from .state_ensemble import StateEnsembleWorldModel

__all__ = ["WORLD_MODEL_FORMATS", "load_world_model"]

#: ``config.json``'s ``"format"`` of each saved world model, and its class
WORLD_MODEL_FORMATS = {StateEnsembleWorldModel.pretrained_format: StateEnsembleWorldModel}
_HINT = "train one with `vlar train world-model`"


def load_world_model(path: str | Path, *, device="cpu") -> ModelBasedEnvBase:
    """The world model saved in ``path`` (``vlar train world-model``), through its class's
    ``from_pretrained`` (which checks the weights)."""
    meta = read_pretrained_config(path, name="world model", hint=_HINT)
    fmt = meta.get("format")
    if fmt not in WORLD_MODEL_FORMATS:
        raise ValueError(
            f"{path} does not hold a world model (format {fmt!r}; known: "
            f"{', '.join(sorted(WORLD_MODEL_FORMATS))}); {_HINT}"
        )
    return WORLD_MODEL_FORMATS[fmt].from_pretrained(path, device=device)
