"""The reasoner's KDE prior: a saved prior folder, or a LeRobot dataset to fit one on.

Examples:
    >>> import tempfile, torch
    >>> from vlar_torchrl.components import PriorSpec
    >>> from vlar_torchrl.prior import KDEPrior
    >>> folder = tempfile.mkdtemp() + "/prior"
    >>> KDEPrior(torch.rand(100, 4)).save_pretrained(folder)
    >>> PriorSpec(folder).build().dim
    4
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from vlar_torchrl.prior import KDEPrior, KDEPriorConfig

__all__ = ["PriorSpec", "load_prior"]


def load_prior(path: str | Path, chunk_size: int = 1, per_task: bool = True) -> KDEPrior:
    """A prior saved by ``vlar train prior`` (``save_pretrained``), or fitted on a LeRobot
    dataset folder on the spot (with ``chunk_size`` and ``per_task``)."""
    path = Path(path)
    if (path / "prior.safetensors").exists():
        return KDEPrior.from_pretrained(path)
    if (path / "meta" / "info.json").exists():
        config = KDEPriorConfig(chunk_size=chunk_size, per_task=per_task)
        return KDEPrior.from_lerobot_dataset(path, config)
    raise FileNotFoundError(
        f"{path} is neither a saved prior (prior.safetensors) nor a LeRobot dataset "
        "(meta/info.json); fit one with `vlar train prior` or collect one with `vlar collect`"
    )


@dataclass
class PriorSpec:
    """A :class:`~vlar_torchrl.prior.KDEPrior`: the folder ``path`` of a saved prior, or
    of a LeRobot dataset to fit one on (one KDE per instruction when ``per_task``; over
    chunks of the reasoner's ``chunk_size`` actions)."""

    path: str
    per_task: bool = True

    def validate(self) -> None:
        pass

    def build(self, chunk_size: int = 1) -> KDEPrior:
        return load_prior(self.path, chunk_size=chunk_size, per_task=self.per_task)
