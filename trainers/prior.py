"""Fit the KDE action prior (paper eq. 6) on a LeRobot demonstration dataset and save it.

The prior is written with ``KDEPrior.save_pretrained`` (``prior.safetensors`` and
``config.json``) into ``out``, next to ``fit_prior_config.json``, this run's options. The
folder is written under ``<out>.partial`` and renamed when complete, so ``out`` only ever
holds a finished prior.

Examples:
    >>> from vlar_torchrl.trainers.prior import FitPriorConfig
    >>> FitPriorConfig().prior.bandwidth
    'scott'
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from vlar_torchrl.prior import KDEPrior, KDEPriorConfig

from .run_dir import config_json

__all__ = ["FitPriorConfig", "fit_prior"]

CONFIG_FILE = "fit_prior_config.json"


@dataclass
class FitPriorConfig:
    """A prior fit.

    Attributes:
        dataset: the LeRobot dataset folder (as written by ``vlar collect``).
        out: the folder of the fitted prior (must not exist).
        prior: chunk size, per-task, bandwidth, covariance, subsampling.
        action_key: the dataset feature holding the actions.
        num_samples: ``N``, the candidates the prior module draws per expansion.
        num_children: ``k``, the candidates it keeps.
    """

    dataset: Path = Path("data/mw-dev-demos")
    out: Path = Path("runs/prior")
    prior: KDEPriorConfig = field(default_factory=KDEPriorConfig)
    action_key: str = "action"
    num_samples: int = 256
    num_children: int = 8

    def validate(self) -> None:
        self.prior.validate()
        if not 1 <= self.num_children <= self.num_samples:
            raise ValueError(
                f"need 1 <= num_children <= num_samples, got {self.num_children} and "
                f"{self.num_samples}"
            )

    def to_json(self) -> dict:
        return config_json(self)


def fit_prior(cfg: FitPriorConfig) -> dict:
    """Fit a :class:`~vlar_torchrl.prior.KDEPrior` on ``cfg.dataset`` and save it to ``cfg.out``.

    Returns:
        ``out``, ``dim``, ``chunk_size``, ``action_dim``, ``tasks`` (None unless per-task),
        ``num_points`` (per KDE) and ``seconds``.
    """
    cfg.validate()
    out = Path(cfg.out)
    if out.exists():
        raise FileExistsError(
            f"{out} already exists; choose another --out, or delete the folder to refit"
        )
    dataset = Path(cfg.dataset)
    if not (dataset / "meta" / "info.json").is_file():
        raise FileNotFoundError(
            f"{dataset} is not a LeRobot dataset folder (no meta/info.json); pass --dataset "
            "with a folder written by `vlar collect`"
        )
    t0 = time.perf_counter()
    prior = KDEPrior.from_lerobot_dataset(
        dataset,
        cfg.prior,
        action_key=cfg.action_key,
        num_samples=cfg.num_samples,
        num_children=cfg.num_children,
    )
    seconds = time.perf_counter() - t0
    staging = out.with_name(out.name + ".partial")
    if staging.exists():
        shutil.rmtree(staging)  # left by an interrupted fit
    prior.save_pretrained(staging)
    (staging / CONFIG_FILE).write_text(json.dumps(cfg.to_json(), indent=2))
    staging.rename(out)
    return {
        "out": str(out),
        "dim": prior.dim,
        "chunk_size": prior.chunk_size,
        "action_dim": prior.action_dim,
        "tasks": prior.tasks,
        "num_points": prior.num_points,
        "seconds": seconds,
    }
