"""What a pipeline stage ran with: the trained parts its options name, by content.

The pipeline keeps a stage's folder when it is run again (an evaluation resumes, the
search's episodes are topped up), and an evaluation resumes a folder whose options are
unchanged. Its options name the trained parts by path, so a part trained again into the
same folder (a world model retrained on more of the search's episodes, say) leaves the
options as they were: the folder would resume, or be reported, with episodes of the old
part and the new mixed. Each stage therefore records, in ``out/inputs/<stage>.json``,
the content hash of every trained part its options name (every folder among their
values) and its other options as they are, and a stage whose folder exists is refused
when one of them has changed since.
Folders made before the record existed are not checked. Neither TorchRL nor LeRobot
tracks what a run directory was made from, hence this module.

Example:
    >>> parts_of({"world_model": "no/such/folder", "alpha": 0.5})
    {}
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

__all__ = ["check_stage_inputs", "fingerprint", "parts_of", "settings_of"]


def _leaves(options: dict, prefix: str = ""):
    """``(dotted name, value, is a folder)`` of every non-dict value of ``options``."""
    for key, value in options.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            yield from _leaves(value, prefix=f"{name}.")
        else:
            yield name, value, _is_folder(value)


def _is_folder(value) -> bool:
    return isinstance(value, str) and Path(value).is_dir()


def parts_of(options: dict) -> dict[str, str]:
    """The trained parts ``options`` names: each value (nested options included) that is
    an existing folder, keyed by its dotted option name (``base_args.path``)."""
    return {name: value for name, value, part in _leaves(options) if part}


def fingerprint(folder: str | Path) -> str:
    """SHA-256 of a trained part: of its weights (every ``*.safetensors`` file under it,
    by relative name and content), or of every file where it holds none. Logs and
    metrics beside the weights do not count."""
    folder = Path(folder)
    files = sorted(folder.rglob("*.safetensors")) or sorted(
        p for p in folder.rglob("*") if p.is_file()
    )
    digest = hashlib.sha256()
    for path in files:
        digest.update(str(path.relative_to(folder)).encode() + b"\0")
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def _what_changed(name: str, saved: dict, now: dict) -> str:
    """One changed part of :func:`check_stage_inputs`, as the error names it."""
    if name not in now:
        return f"{name} ({saved[name]['path']}) is no longer among this run's options"
    if name not in saved:
        return f"{name} ({now[name]['path']}) is new to this run's options"
    return f"{name} ({now[name]['path']}) changed since (trained again?)"


def settings_of(options: dict) -> dict:
    """The options that are not trained parts, flat by dotted name (what
    :func:`check_stage_inputs` compares as they are; the parts it compares by content)."""
    return {name: value for name, value, part in _leaves(options) if not part}


def check_stage_inputs(out: Path, stage: str, folder: Path, options: dict) -> None:
    """Refuse to go on with ``folder`` (stage ``stage`` of the run in ``out``) if a trained
    part its ``options`` name has changed since the stage first ran, or another of its
    options (:func:`settings_of`); record both when the stage starts afresh (``folder``
    absent). Records made before the options were recorded check the parts only.

    Raises:
        FileExistsError: naming the parts or options that changed and the folder to move
            aside.
    """
    record = out / "inputs" / f"{stage}.json"
    now = {
        name: {"path": path, "sha256": fingerprint(path)}
        for name, path in parts_of(options).items()
    }
    settings = json.loads(json.dumps(settings_of(options), default=str))
    if folder.exists():
        if not record.exists():  # made before the record existed: not checked
            return
        saved = json.loads(record.read_text())
        saved_settings = None
        if saved.get("format") == 2:
            saved, saved_settings = saved["parts"], saved["settings"]
        changed = sorted(
            name
            for name in set(saved) | set(now)
            if saved.get(name, {}).get("sha256") != now.get(name, {}).get("sha256")
        )
        described = [_what_changed(name, saved, now) for name in changed]
        if saved_settings is not None:
            described += [
                f"{name} was {saved_settings.get(name, '(unset)')!r}, is now "
                f"{settings.get(name, '(unset)')!r}"
                for name in sorted(set(saved_settings) | set(settings))
                if saved_settings.get(name) != settings.get(name)
            ]
        if described:
            raise FileExistsError(
                f"[{stage}] {folder} ran with other trained parts or options than this "
                f"run's: {'; '.join(described)}. Move {folder} aside (or delete it) to run "
                "it again with them"
            )
        return
    record.parent.mkdir(parents=True, exist_ok=True)
    tmp = record.with_suffix(".json.tmp")
    body = {"format": 2, "parts": now, "settings": settings}
    tmp.write_text(json.dumps(body, indent=2, sort_keys=True) + "\n")
    tmp.replace(record)
