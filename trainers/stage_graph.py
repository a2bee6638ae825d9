"""A pipeline as a declared graph of stages, and the one rule that reuses a stage.

Each stage is declared once (:class:`Stage`): its name, the folder it writes, the folders
it reads (other stages' folders, or a dataset given from outside), the options it runs
with, and the step that makes its folder. :func:`plan` checks every stage against its
record, ``<out>/stages/<name>.json``, before any stage runs:

* the folder is absent: the stage runs (and records its options and the fingerprint of
  each folder it reads as it starts);
* the folder exists and its record holds the same options and the same inputs (the
  fingerprints of the folders it read): the stage is reused;
* anything else is refused before anything is written: the error names the stage, each
  option that changed (``value_steps was 3000, is now 50``) or input that changed, and
  the fix (rerun with the options that made it, or move the folder and the folders made
  from it aside).

A stage whose input is made again by this run is refused too: a folder is never reused
after what it was made from has changed. Stages that grow (an evaluation given more
episodes) leave that option out of their record: their own runner resumes them.

Neither TorchRL nor LeRobot tracks what a run directory was made from, hence this module.

Example:
    >>> from pathlib import Path
    >>> made = []
    >>> stage = Stage("fit", Path("/nonexistent/prior"), inputs=(), options={"bandwidth": 0.1},
    ...               run=lambda: made.append("fit"))
    >>> [(s.name, action) for s, action in plan([stage], Path("/nonexistent"))]
    [('fit', 'run')]
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from vlar_torchrl.pretrained import check_weight_files

__all__ = ["Stage", "StaleStageError", "fingerprint", "plan", "record_start"]

#: where a run keeps the records of its stages, under its folder
RECORDS = "stages"


class StaleStageError(FileExistsError):
    """A stage's folder was made with other options or inputs than this run's."""


@dataclass(frozen=True)
class Stage:
    """One stage of a pipeline.

    Attributes:
        name: the stage's name (``train-value``), in the log and its record's file name.
        folder: the folder it writes.
        inputs: the folders it reads, by the name its record keeps them under.
        options: everything else that decides its output, as JSON values (the run's
            options it reads, by their names, and its layout seed).
        run: makes ``folder``; returns what the pipeline reports for the stage.
        external: the folder is given from outside (a dataset of another run): never
            run, only read.
        grows: options that may grow between runs (an evaluation's episodes): the
            stage then resumes its folder (its own runner adds what is missing), and
            they are left out of the comparison with its record.
    """

    name: str
    folder: Path
    inputs: tuple[tuple[str, Path], ...] | tuple = ()
    options: dict = field(default_factory=dict)
    run: Callable[[], object] | None = None
    external: bool = False
    grows: tuple[str, ...] = ()


def fingerprint(folder: str | Path) -> str:
    """SHA-256 of a folder a stage reads or wrote: of a LeRobot dataset's ``meta/``
    files (rewritten by any collection that adds or changes an episode), of a trained
    part's weights (its ``*.safetensors`` files), or else of all its files. Logs and
    metrics beside the weights do not count."""
    folder = Path(folder)
    root = folder / "meta" if (folder / "meta" / "info.json").is_file() else folder
    files = sorted(root.rglob("*.safetensors")) or sorted(p for p in root.rglob("*") if p.is_file())
    digest = hashlib.sha256()
    for path in files:
        digest.update(str(path.relative_to(root)).encode() + b"\0")
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def _as_json(value):
    return json.loads(json.dumps(value, default=str))


def _record_path(out: Path, stage: Stage) -> Path:
    return Path(out) / RECORDS / f"{stage.name}.json"


def _made_from(stages: Sequence[Stage], name: str) -> list[str]:
    """The stages at or after ``name`` that read its folder, directly or not."""
    by_folder = {Path(s.folder): s.name for s in stages}
    stale, after = {name}, []
    for s in stages:
        if s.name == name or any(by_folder.get(Path(p)) in stale for _, p in s.inputs):
            stale.add(s.name)
            after.append(s.name)
    return after


def _refuse(stages, stage: Stage, why: list[str], fix: str) -> StaleStageError:
    folders = [str(s.folder) for s in stages if s.name in _made_from(stages, stage.name)]
    folders = [f for f in folders if Path(f).exists()]
    return StaleStageError(
        f"[{stage.name}] {stage.folder} was made with other options or inputs than this "
        f"run's: {'; '.join(why)}. {fix}, or move these folders aside (or delete them) to "
        f"make them again: {', '.join(folders)}"
    )


def plan(stages: Sequence[Stage], out: Path) -> list[tuple[Stage, str]]:
    """What each stage does this run, ``"run"``, ``"reuse"`` or ``"resume"`` (a stage
    that grows), checked for all of them before any runs.

    Raises:
        StaleStageError: a stage's folder was made with other options or inputs (or
            without a record), or an input it was made from is made again by this run.
        FileNotFoundError: an external input is missing.
    """
    actions: dict[str, str] = {}
    by_folder = {Path(s.folder): s for s in stages}
    prints: dict[Path, str] = {}
    for stage in stages:
        folder = Path(stage.folder)
        if stage.external:
            if not folder.exists():
                raise FileNotFoundError(f"[{stage.name}] {folder} does not exist")
            actions[stage.name] = "reuse"
            continue
        if not folder.exists():
            actions[stage.name] = "run"
            continue
        remade = [
            f"{name} ({path}) is made again by this run"
            for name, path in stage.inputs
            if Path(path) in by_folder and actions.get(by_folder[Path(path)].name) == "run"
        ]
        if remade:
            raise _refuse(stages, stage, remade, "Rerun with the options that made them")
        record = _record_path(out, stage)
        if not record.is_file():
            raise StaleStageError(
                f"[{stage.name}] {folder} exists but {record} does not record what made it "
                "(a folder made by hand, or by an older vlar): move it aside (or delete "
                "it) to make it again"
            )
        saved = json.loads(record.read_text())
        why = _differences(saved, stage, prints)
        if why:
            raise _refuse(stages, stage, why, "Rerun with the options that made it")
        actions[stage.name] = "resume" if stage.grows else "reuse"
    return [(stage, actions[stage.name]) for stage in stages]


def _differences(saved: dict, stage: Stage, prints: dict) -> list[str]:
    """What differs between a stage's record and this run's stage, as the error says."""
    why = []
    options, was = _as_json(stage.options), saved.get("options", {})
    for name in sorted((set(options) | set(was)) - set(stage.grows)):
        if options.get(name) != was.get(name):
            why.append(
                f"{name} was {was.get(name, '(unset)')!r}, is now {options.get(name, '(unset)')!r}"
            )
    inputs = {name: Path(path) for name, path in stage.inputs}
    was_inputs = saved.get("inputs", {})
    for name in sorted(set(inputs) | set(was_inputs)):
        if name not in inputs:
            why.append(f"{name} is no longer one of its inputs")
            continue
        if name not in was_inputs:
            why.append(f"{name} ({inputs[name]}) is a new input")
            continue
        path = inputs[name]
        if path not in prints:
            prints[path] = fingerprint(path) if path.exists() else "(missing)"
        if prints[path] != was_inputs[name]["sha256"]:
            try:  # a damaged file is named as such, not taken for a part trained again
                check_weight_files(path)
            except ValueError as damage:
                why.append(f"{name} is damaged: {damage}")
            else:
                why.append(f"{name} ({path}) changed since it was made from it")
    return why


def record_start(out: Path, stage: Stage) -> None:
    """Record the options and inputs ``stage`` starts with (a temporary file renamed, so
    a kill never leaves half a record)."""
    record = _record_path(out, stage)
    record.parent.mkdir(parents=True, exist_ok=True)
    body = {
        "stage": stage.name,
        "folder": str(stage.folder),
        "options": _as_json(stage.options),
        "inputs": {
            name: {"path": str(path), "sha256": fingerprint(path)} for name, path in stage.inputs
        },
    }
    tmp = record.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(body, indent=2, sort_keys=True) + "\n")
    tmp.replace(record)
