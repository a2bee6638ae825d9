"""A training run's folder: ``<out>.partial`` while it runs, renamed to ``out`` when done.

Every trainer keeps its options (``run_config``) and its latest checkpoint in the partial
folder, so the same command resumes an interrupted run, and refuses to resume it with
other options or on datasets that changed since it started (a fingerprint of each
dataset's ``meta/`` folder, which any collection that adds or changes an episode
rewrites: resuming would mix weights fitted to the old data with the new data's
statistics). Checkpoints are written to a temporary file and renamed, so a kill never
leaves a half-written one.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from .stage_graph import fingerprint

__all__ = ["RunDir", "TrainingOptions", "held_out_episodes"]

CHECKPOINT = "checkpoint.pt"
#: the fingerprints of the run's datasets, beside its options in the partial folder
DATA_FINGERPRINTS = "data_fingerprints.json"


@dataclass
class TrainingOptions:
    """Options every trainer shares (its config dataclass inherits them).

    Attributes:
        steps: optimiser steps.
        batch_size: samples per step.
        lr: Adam's learning rate.
        val_fraction: share of the episodes held out.
        checkpoint_every: steps between checkpoints.
        seed: seeds the split, the initialisation and the batches.
    """

    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    val_fraction: float = 0.2
    checkpoint_every: int = 500
    seed: int = 0

    def validate_training(self) -> None:
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        for name in ("steps", "batch_size", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")

    def to_json(self) -> dict:
        return config_json(self)


def config_json(cfg) -> dict:
    """A config dataclass as JSON values (paths as strings, tuples as lists), so that it
    compares equal to what ``json.loads`` gives back from its saved file."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def held_out_episodes(
    episode: torch.Tensor, val_fraction: float, generator: torch.Generator
) -> torch.Tensor:
    """A seeded random ``val_fraction`` of the episodes in ``episode`` (at least one, and
    never all)."""
    episodes = torch.unique(episode)
    shuffled = episodes[torch.randperm(episodes.numel(), generator=generator)]
    held = shuffled[: max(1, round(val_fraction * episodes.numel()))]
    if held.numel() >= episodes.numel():
        raise ValueError(f"{episodes.numel()} episodes leave none for training; add episodes")
    return held


def _changed(saved: dict, now: dict, defaults: dict, prefix: str = "") -> list:
    """The options (``model.NAME`` for nested ones) whose saved value differs from this
    run's, an option the saved run lacks read at its default."""
    out = []
    for key in sorted(set(saved) | set(now)):
        default = defaults.get(key)
        old, new = saved.get(key, default), now.get(key, default)
        if isinstance(old, dict) and isinstance(new, dict):
            nested = default if isinstance(default, dict) else {}
            out += _changed(old, new, nested, f"{prefix}{key}.")
        elif old != new:
            out.append(prefix + key)
    return out


def _saved_prints(record: Path, prints: dict) -> dict:
    """The fingerprints an interrupted run recorded (``prints`` for a run made before
    they were recorded: not checked)."""
    return json.loads(record.read_text()) if record.exists() else prints


class RunDir:
    """The folders of one run. ``config_name`` is where the run's options are saved;
    ``data`` the dataset folders it trains on (one or several), fingerprinted;
    ``defaults`` the options' defaults (as ``run_config``): an interrupted run saved
    before an option existed resumes where this run has it at its default."""

    def __init__(self, out: str | Path, run_config: dict, config_name: str, data=(), defaults=None):
        self.out = Path(out)
        defaults = defaults or {}
        data = [data] if isinstance(data, (str, Path)) else list(data)
        prints = {str(folder): fingerprint(folder) for folder in data}
        self.partial = Path(str(out) + ".partial")
        if self.out.exists():
            raise FileExistsError(f"{self.out} already exists; choose another --out or delete it")
        path = self.partial / config_name
        record = self.partial / DATA_FINGERPRINTS
        if path.exists() and {p.name for p in self.partial.iterdir()} <= {path.name, record.name}:
            # a run that failed before it wrote anything but its options (bad input, say)
            # kept nothing: it does not block its corrected rerun
            saved = json.loads(path.read_text())
            if _changed(saved, run_config, defaults) or _saved_prints(record, prints) != prints:
                print(
                    f"vlar: {self.partial} holds only the options of a run that stopped "
                    "before its first checkpoint; replacing it with this run",
                    file=sys.stderr,
                )
                shutil.rmtree(self.partial)
        if path.exists():
            diff = _changed(json.loads(path.read_text()), run_config, defaults)
            if diff:
                raise FileExistsError(
                    f"{self.partial} holds an interrupted run with other options "
                    f"({', '.join(diff)}); resume it with the same options or delete it"
                )
            saved = _saved_prints(record, prints)
            changed = sorted(k for k in set(saved) | set(prints) if saved.get(k) != prints.get(k))
            if changed:
                raise FileExistsError(
                    f"{self.partial} holds an interrupted run whose data changed since it "
                    f"started ({', '.join(changed)}: episodes added or rewritten); delete it "
                    "to train on the data as it is now"
                )
        else:
            self.partial.mkdir(parents=True, exist_ok=True)
            record.write_text(json.dumps(prints, indent=2))
            path.write_text(json.dumps(run_config, indent=2))

    @classmethod
    def for_config(cls, cfg, config_name: str, data=()) -> RunDir:
        """The run of the trainer config ``cfg`` (a dataclass with ``out`` and
        ``to_json()`` whose fields all have defaults): its options, and their defaults
        read from ``type(cfg)()``."""
        return cls(cfg.out, cfg.to_json(), config_name, data=data, defaults=type(cfg)().to_json())

    def resume(self, model, optimizer, generator: torch.Generator) -> int:
        """Load the last checkpoint into the model, optimiser and batch generator, if any;
        returns the step to continue from (0 for a fresh run)."""
        path = self.partial / CHECKPOINT
        if not path.exists():
            return 0
        state = torch.load(path, map_location="cpu", weights_only=False)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        return state["step"]

    def fit(
        self,
        model: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        generator: torch.Generator,
        loss_fn,
        options: TrainingOptions,
        *,
        desc: str,
        progress: bool = True,
    ) -> None:
        """Resume from the last checkpoint, then take optimiser steps on ``loss_fn()`` (a
        scalar loss of a batch it draws with ``generator``) up to ``options.steps``, with a
        progress bar and a checkpoint every ``options.checkpoint_every`` steps and at the
        end. The model is in train mode meanwhile and left in eval mode."""
        steps, checkpoint_every = options.steps, options.checkpoint_every
        step = self.resume(model, optimizer, generator)
        bar = tqdm(total=steps, initial=step, desc=desc, disable=not progress)
        model.train()
        while step < steps:
            loss = loss_fn()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            step += 1
            bar.update(1)
            if step % 50 == 0:
                bar.set_postfix(loss=f"{loss.item():.4f}", refresh=False)
            if step % checkpoint_every == 0 or step == steps:
                self.save_checkpoint(model, optimizer, generator, step)
        bar.close()
        model.eval()

    def save_checkpoint(self, model, optimizer, generator: torch.Generator, step: int) -> None:
        tmp = self.partial / (CHECKPOINT + ".tmp")
        state = {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "generator": generator.get_state(),
            "step": step,
        }
        torch.save(state, tmp)
        tmp.replace(self.partial / CHECKPOINT)

    def finish(self) -> Path:
        """Drop the checkpoint (and the data's fingerprints, its guard) and publish the
        folder under ``out``."""
        (self.partial / CHECKPOINT).unlink(missing_ok=True)
        (self.partial / DATA_FINGERPRINTS).unlink(missing_ok=True)
        shutil.move(str(self.partial), str(self.out))
        return self.out
