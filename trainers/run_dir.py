"""A training run's folder: ``<out>.partial`` while it runs, renamed to ``out`` when done.

Every trainer keeps its options (``run_config``) and its latest checkpoint in the partial
folder, so the same command resumes an interrupted run, and refuses to resume it with
other options. Checkpoints are written to a temporary file and renamed, so a kill never
leaves a half-written one.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch

__all__ = ["RunDir"]

CHECKPOINT = "checkpoint.pt"


class RunDir:
    """The folders of one run. ``config_name`` is where the run's options are saved."""

    def __init__(self, out: str | Path, run_config: dict, config_name: str):
        self.out = Path(out)
        self.partial = Path(str(out) + ".partial")
        if self.out.exists():
            raise FileExistsError(f"{self.out} already exists; choose another --out or delete it")
        path = self.partial / config_name
        if path.exists():
            saved = json.loads(path.read_text())
            if saved != run_config:
                diff = sorted(
                    k for k in set(saved) | set(run_config) if saved.get(k) != run_config.get(k)
                )
                raise FileExistsError(
                    f"{self.partial} holds an interrupted run with other options "
                    f"({', '.join(diff)}); resume it with the same options or delete it"
                )
        else:
            self.partial.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(run_config, indent=2))

    def load_checkpoint(self) -> dict | None:
        path = self.partial / CHECKPOINT
        return torch.load(path, map_location="cpu", weights_only=False) if path.exists() else None

    def save_checkpoint(self, state: dict) -> None:
        tmp = self.partial / (CHECKPOINT + ".tmp")
        torch.save(state, tmp)
        tmp.replace(self.partial / CHECKPOINT)

    def finish(self) -> Path:
        """Drop the checkpoint and publish the folder under ``out``."""
        (self.partial / CHECKPOINT).unlink(missing_ok=True)
        shutil.move(str(self.partial), str(self.out))
        return self.out
