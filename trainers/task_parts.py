"""A collection that runs task by task into ``<out>.partial`` and resumes where it stopped.

The search-side collection (:mod:`~vlar_torchrl.trainers.siblings`) records tensors per
task that are not LeRobot episodes (groups of imagined branches of one root). Each
finished task is one safetensors file in the ``.partial`` folder, written whole or not at
all; an interrupted collection reruns with the same options and continues at its next
task; options that differ are refused. When every task is done the parts are merged into
one file, the collection's ``info.json`` is written and the folder is renamed to ``out``.

Example:
    >>> import tempfile, torch
    >>> from pathlib import Path
    >>> out = Path(tempfile.mkdtemp()) / "parts"
    >>> part = lambda task, index: {"x": torch.full((2,), float(index))}
    >>> partial, merged = collect_task_parts(out, {"n": 1}, "config.json", ["a", "b"], part,
    ...                                      progress=False)
    >>> merged["x"].tolist()
    [0.0, 0.0, 1.0, 1.0]
    >>> publish_task_parts(partial, out, "parts.safetensors", merged, {"rows": 4}).name
    'parts'
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import torch

__all__ = ["collect_task_parts", "load_task_parts", "publish_task_parts"]


def _part(partial: Path, index: int) -> Path:
    return partial / f"task-{index:03d}.safetensors"


def collect_task_parts(
    out: str | Path,
    options: dict,
    config_name: str,
    tasks: list[str],
    collect_task: Callable[[str, int], dict | None],
    *,
    desc: str = "tasks",
    empty_message: str = "nothing recorded",
    progress: bool = True,
) -> tuple[Path, dict | None]:
    """Runs ``collect_task(task, index)`` (a dict of tensors, or ``None`` when the task
    has nothing to record) for each task not yet done in ``<out>.partial``; returns the
    partial folder and the parts concatenated along their first dim (``None`` when no
    task recorded anything). ``options`` (JSON values) are saved as ``config_name``."""
    from safetensors.torch import load_file, save_file
    from tqdm.auto import tqdm

    out, partial = Path(out), Path(str(out) + ".partial")
    if out.exists():
        raise FileExistsError(f"{out} already exists; choose another --out or delete it")
    saved = partial / config_name
    if saved.exists() and json.loads(saved.read_text()) != options:
        raise FileExistsError(
            f"{partial} holds an interrupted collection with other options; resume it with "
            "the same options or delete it"
        )
    partial.mkdir(parents=True, exist_ok=True)
    saved.write_text(json.dumps(options, indent=2))
    bar = tqdm(tasks, desc=desc, unit="task", disable=not progress)
    for index, task in enumerate(bar):
        path = _part(partial, index)
        if path.exists():
            continue
        part = collect_task(task, index)
        if part is None:
            bar.write(f"{task}: {empty_message}")
            part = {"empty": torch.zeros(0)}
        tmp = path.with_suffix(".tmp")
        save_file({k: v.contiguous() for k, v in part.items()}, str(tmp))
        tmp.rename(path)  # a task's file is whole or absent
    pieces = [load_file(str(_part(partial, i))) for i in range(len(tasks))]
    pieces = [p for p in pieces if "empty" not in p]
    if not pieces:
        return partial, None
    return partial, {key: torch.cat([p[key] for p in pieces]) for key in pieces[0]}


def publish_task_parts(partial: Path, out: str | Path, file: str, merged: dict, info: dict) -> Path:
    """Writes ``merged`` as ``file`` and ``info`` as ``info.json`` into ``partial``, drops
    the per-task parts and renames the folder to ``out``."""
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in merged.items()}, str(partial / file))
    for path in partial.glob("task-*.safetensors"):
        path.unlink()
    (partial / "info.json").write_text(json.dumps(info, indent=2))
    partial.rename(out)
    return Path(out)


def load_task_parts(root: str | Path, file: str, command: str) -> dict:
    """The tensors of ``file`` in the finished collection ``root`` (made by ``command``,
    named in the error when ``root`` holds none)."""
    from safetensors.torch import load_file

    root = Path(root)
    path = root / file
    if not path.exists():
        unfinished = Path(str(root) + ".partial").exists()
        hint = " (an unfinished collection: rerun its command)" if unfinished else ""
        raise FileNotFoundError(f"{root} holds no {file}: not a `{command}` folder{hint}")
    return load_file(str(path))
