"""Saving a whole reasoner: its :class:`~vlar_torchrl.components.ReasonerSpec` and every
saved component it loads, in one folder that rebuilds it anywhere.

The folder holds ``config.json`` (``{"format": "vlar_torchrl.VLAReasoner",
"format_version", "task", "spec", "components"}``: the spec as JSON, with the folder of
each component it loads rewritten relative to the saved folder) and one sub-folder per
component: ``world_model/`` and ``value/`` (copies of their saved folders), ``prior/``
(the KDE prior, saved with :meth:`~vlar_torchrl.prior.KDEPrior.save_pretrained`; one
fitted on a dataset is saved fitted) and ``base/`` (the base policy's ``"path"``
argument, a LeRobot or visuomotor policy folder). Components without a folder (the
simulator, the oracle value, a scripted base policy) are rebuilt from the spec. Loading
reads it back with the checks of :mod:`vlar_torchrl.pretrained` (a missing folder or
file, corrupt JSON, another format, a newer version: an error naming the file and the
fix) and builds the same reasoner.

Examples:
    >>> import tempfile
    >>> from vlar_torchrl.reasoner_io import SpecReasoner
    >>> spec = {"base": {"policy": "expert"}, "planner": {"type": "horizon", "horizon": {
    ...     "horizon": 2, "continuation": 2, "num_children": 3, "num_expansions": 1,
    ...     "max_depth": 1}}}
    >>> reasoner = SpecReasoner.from_spec(spec, "reach")
    >>> folder = tempfile.mkdtemp() + "/reasoner"
    >>> reasoner.save_pretrained(folder)
    >>> again = SpecReasoner.from_pretrained(folder)
    >>> again.spec == reasoner.spec, again.task
    (True, 'reach')
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from vlar_torchrl.components import ReasonerSpec
from vlar_torchrl.pretrained import CONFIG_FILE, PRETRAINED_FORMATS, read_pretrained_config
from vlar_torchrl.reasoner import VLAReasoner

__all__ = ["REASONER_FILE", "SpecReasoner", "load_reasoner", "read_reasoner", "save_reasoner"]

REASONER_FILE = CONFIG_FILE  # config.json, as every saved folder
FORMAT = "vlar_torchrl.VLAReasoner"
FORMAT_VERSION = 1
_HINT = (
    "save the reasoner again with SpecReasoner.save_pretrained(folder) "
    "(or vlar_torchrl.reasoner_io.save_reasoner)"
)


class SpecReasoner(VLAReasoner):
    """A :class:`~vlar_torchrl.reasoner.VLAReasoner` that remembers the spec and the task
    it was built from, so it saves whole: :meth:`save_pretrained`, :meth:`from_pretrained`.

    Build one with :meth:`from_spec` (what ``ReasonerSpec.build`` builds, as this class).
    """

    spec: ReasonerSpec
    task: str

    @classmethod
    def from_spec(cls, spec: ReasonerSpec | dict, task: str, env=None) -> SpecReasoner:
        """``ReasonerSpec.build(task, env)``, remembering ``spec`` and ``task``."""
        spec = spec if isinstance(spec, ReasonerSpec) else ReasonerSpec.from_dict(spec)
        reasoner = spec.build(task, env)
        reasoner.__class__ = cls  # the same module: this class only adds saving
        reasoner.spec, reasoner.task = spec, task
        return reasoner

    def save_pretrained(self, directory: str | Path) -> None:
        """Write the reasoner into ``directory`` (see the module docstring)."""
        save_reasoner(self, directory)

    @classmethod
    def from_pretrained(
        cls, directory: str | Path, env=None, *, task: str | None = None
    ) -> SpecReasoner:
        """The reasoner saved in ``directory``, built around ``env`` (as for
        ``ReasonerSpec.build``) for its saved task, or ``task``."""
        spec, saved_task = read_reasoner(directory)
        return cls.from_spec(spec, task or saved_task, env)


def _component_folders(spec: dict) -> dict[str, tuple[list, str]]:
    """``{name: (where in the spec dict, folder)}`` of the components loaded from a folder."""
    found = {}
    for name in ("world_model", "value"):
        part = spec.get(name) or {}
        if isinstance(part.get("path"), str):
            found[name] = ([name, "path"], part["path"])
    prior = spec.get("prior")
    if isinstance(prior, dict) and isinstance(prior.get("path"), str):
        found["prior"] = (["prior", "path"], prior["path"])
    args = (spec.get("base") or {}).get("args") or {}
    if isinstance(args.get("path"), str):
        found["base"] = (["base", "args", "path"], args["path"])
    return found


def _holds_reasoner(directory: Path) -> bool:
    try:
        return read_pretrained_config(directory).get("format") == FORMAT
    except (OSError, ValueError):
        return False


def _set(data: dict, where: list, value: Any) -> None:
    for key in where[:-1]:
        data = data[key]
    data[where[-1]] = value


def save_reasoner(
    reasoner: VLAReasoner,
    directory: str | Path,
    *,
    spec: ReasonerSpec | dict | None = None,
    task: str | None = None,
) -> None:
    """Save ``reasoner``, built from ``spec`` (default: the one it remembers, see
    :class:`SpecReasoner`) for ``task``, into ``directory``: ``reasoner.json`` and a copy
    of each component folder. An earlier saved reasoner there is replaced; another
    existing folder is refused."""
    spec = spec if spec is not None else getattr(reasoner, "spec", None)
    task = task if task is not None else getattr(reasoner, "task", None)
    if spec is None or task is None:
        raise ValueError(
            "this reasoner does not know the spec and task it was built from: build it "
            "with SpecReasoner.from_spec(spec, task, env), or pass spec= and task="
        )
    spec = spec if isinstance(spec, ReasonerSpec) else ReasonerSpec.from_dict(spec)
    directory = Path(directory)
    if directory.exists() and not _holds_reasoner(directory):
        if not directory.is_dir() or any(directory.iterdir()):
            raise FileExistsError(
                f"{directory} exists and holds no saved reasoner; choose another folder"
            )
    staging = directory.with_name(directory.name + ".partial")
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    data = json.loads(json.dumps(spec.to_dict()))  # tuples as lists
    components: dict[str, str] = {}
    copied: dict[str, str] = {}  # source folder -> its copy (one component may be two)
    for name, (where, source) in _component_folders(data).items():
        key = str(Path(source).resolve())
        if key not in copied:
            if name == "prior":
                prior = spec.prior.build(chunk_size=spec.chunk_size or 1)
                prior.save_pretrained(staging / name)
            else:
                if not Path(source).is_dir():
                    raise FileNotFoundError(
                        f"the reasoner's {name} folder {source} is gone: it cannot be saved "
                        "with the reasoner; restore it or save the component again"
                    )
                shutil.copytree(source, staging / name)
            copied[key] = name
        _set(data, where, copied[key])
        components[name] = copied[key]
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "task": task,
        "spec": data,
        "components": components,
    }
    (staging / REASONER_FILE).write_text(json.dumps(meta, indent=2))
    if directory.exists():
        shutil.rmtree(directory)
    staging.rename(directory)


def read_reasoner(directory: str | Path) -> tuple[ReasonerSpec, str]:
    """The spec (component folders resolved inside ``directory``) and the task of a saved
    reasoner, or a clear error naming the file and the fix."""
    meta = read_pretrained_config(directory, name="reasoner", hint=_HINT)
    directory = Path(directory)
    path = directory / REASONER_FILE
    found = meta.get("format")
    if found != FORMAT:
        other = PRETRAINED_FORMATS.get(found) if isinstance(found, str) else None
        load = f" (load it with {other.__name__}.from_pretrained)" if other else ""
        raise ValueError(
            f"{directory} does not hold a saved reasoner: its {REASONER_FILE} says format "
            f"{found!r}{load}, a reasoner's is {FORMAT!r}; {_HINT}"
        )
    version = meta.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(f"{path} is corrupt: format_version {version!r}; {_HINT}")
    if version > FORMAT_VERSION:
        raise ValueError(
            f"{directory} was written by a newer vlar_torchrl ({REASONER_FILE} has "
            f"format_version {version}; this one reads up to {FORMAT_VERSION}): upgrade "
            "vlar_torchrl, or save it again with this version"
        )
    data, task = meta.get("spec"), meta.get("task")
    components = meta.get("components", {})
    if not isinstance(data, dict) or not isinstance(task, str) or not isinstance(components, dict):
        raise ValueError(f"{path} is corrupt: it needs a spec object and a task; {_HINT}")
    for name, (where, folder) in _component_folders(data).items():
        if name in components:
            local = directory / folder
            if not local.is_dir():
                raise FileNotFoundError(
                    f"{directory} misses the folder {local} of the reasoner's {name}; {_HINT}"
                )
            _set(data, where, str(local))
    try:
        spec = ReasonerSpec.from_dict(data)
    except ValueError as err:
        raise ValueError(f"{path} holds an invalid reasoner spec ({err}); {_HINT}") from None
    return spec, task


def load_reasoner(directory: str | Path, env=None, *, task: str | None = None) -> SpecReasoner:
    """:meth:`SpecReasoner.from_pretrained`."""
    return SpecReasoner.from_pretrained(directory, env, task=task)
