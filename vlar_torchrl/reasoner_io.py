"""Saving a whole reasoner: its :class:`~vlar_torchrl.components.ReasonerSpec` and every
saved component it loads, in one folder that rebuilds it anywhere.

The folder holds ``config.json`` (``{"format": "vlar_torchrl.VLAReasoner",
"format_version", "task", "spec", "components", "files"}``: the spec as JSON, with the
folder of each component it loads rewritten relative to the saved folder, and the
entries the save wrote) and one sub-folder per folder the spec loads (every ``"path"``
in it): ``world_model/`` and ``value/`` (copies of their saved folders), ``prior/``
(the KDE prior, saved with :meth:`~vlar_torchrl.prior.KDEPrior.save_pretrained`; one
fitted on a dataset is saved fitted), ``base/`` (the base policy's ``"path"`` argument,
a LeRobot or visuomotor policy folder) and ``rollout_policy/`` (the horizon search's
rollout policy's). The saved ``config.json`` holds no path of the originals. Components
without a folder (the simulator, the oracle value, a scripted base policy) are rebuilt
from the spec. Loading reads it back with the checks of :mod:`vlar_torchrl.pretrained`
(a missing folder or file, corrupt JSON, another format, a newer version: an error
naming the file and the fix) and builds the same reasoner.

Saving never deletes what it did not write: it writes into a new or empty folder, or
over a reasoner it saved before, where it replaces only the entries of that save's
``"files"`` (the user's notes or runs beside them stay); any other folder is refused.
The new save is written into a sibling folder first and moved in by renames. A spec
given to :func:`save_reasoner` that disagrees with the reasoner (its H, R, k, alpha...)
is refused, naming the fields.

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

import dataclasses
import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

from vlar_torchrl.components import ReasonerSpec
from vlar_torchrl.pretrained import CONFIG_FILE, PRETRAINED_FORMATS, read_pretrained_config
from vlar_torchrl.reasoner import VLAReasoner

__all__ = [
    "REASONER_FILE",
    "SpecReasoner",
    "check_spec_matches",
    "load_reasoner",
    "read_reasoner",
    "save_reasoner",
]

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
    """``{name: (where in the spec dict, folder)}`` of every folder the spec loads: each
    string under a ``"path"`` key (the world model, value, prior, base policy, the horizon
    search's rollout policy, a wrapped policy's ``policy_args``), wherever it sits in the
    spec. A name is the
    dotted place of the folder in the spec, the top-level part's name where that is one
    folder (``world_model``, ``value``, ``prior``, ``base``, ``rollout_policy``)."""
    found: dict[str, tuple[list, str]] = {}

    def walk(node, where: list) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                if key == "path" and isinstance(value, str):
                    found[_folder_name(where)] = ([*where, key], value)
                else:
                    walk(value, [*where, key])

    walk(spec, [])
    return found


#: the saved folder's name of a component at a place of the spec
_NAMES = {
    ("world_model",): "world_model",
    ("value",): "value",
    ("prior",): "prior",
    ("base", "args"): "base",
    ("planner", "rollout_policy", "args"): "rollout_policy",
}


def _folder_name(where: list) -> str:
    return _NAMES.get(tuple(where)) or "_".join(str(w) for w in where if w != "args")


def _manifest(meta: dict) -> list[str]:
    """The entries of a saved reasoner's folder that its save wrote (``"files"``; a folder
    saved before that was recorded: ``config.json`` and its components' folders)."""
    files = meta.get("files")
    if isinstance(files, list) and all(isinstance(f, str) for f in files):
        return files
    components = meta.get("components")
    folders = components.values() if isinstance(components, dict) else []
    return [REASONER_FILE, *(f for f in folders if isinstance(f, str))]


def _owned_files(directory: Path) -> list[str] | None:
    """What an earlier save wrote into ``directory``: ``[]`` for a folder that does not
    exist or is empty, the manifest of a saved reasoner, ``None`` for any other folder
    (one this function never writes into)."""
    if not directory.exists():
        return []
    if not directory.is_dir():
        return None
    if not any(directory.iterdir()):
        return []
    try:
        meta = read_pretrained_config(directory)
    except (OSError, ValueError):
        return None
    if meta.get("format") != FORMAT:
        return None
    return [f for f in _manifest(meta) if f and "/" not in f and f not in (".", "..")]


def _set(data: dict, where: list, value: Any) -> None:
    for key in where[:-1]:
        data = data[key]
    data[where[-1]] = value


def _differences(mine, theirs, prefix: str) -> list[str]:
    """The dotted fields in which two configs (dataclasses or values) differ."""
    if dataclasses.is_dataclass(mine) and type(mine) is type(theirs):
        found = []
        for f in dataclasses.fields(mine):
            found += _differences(
                getattr(mine, f.name), getattr(theirs, f.name), f"{prefix}.{f.name}"
            )
        return found
    return [] if mine == theirs else [f"{prefix} (spec {mine!r}, reasoner {theirs!r})"]


def check_spec_matches(reasoner: VLAReasoner, spec: ReasonerSpec) -> None:
    """Refuse ``spec`` where it describes another reasoner than ``reasoner``: its
    reasoner options (alpha, search_every, chunk_size), its planner's kind and options
    (the horizon search's H, R, k...; Algorithm 1's search; CEM's and MPPI's), each
    compared with what ``reasoner`` runs. A ``ValueError`` names the fields."""
    from vlar_torchrl.search import MCTSPlanner
    from vlar_torchrl.search.horizon import HorizonPlanner
    from vlar_torchrl.search.mpc import MPCPlanner

    found = []
    config = spec.reasoner_config()
    if float(config.alpha) != float(reasoner.alpha):
        found.append(f"alpha (spec {config.alpha!r}, reasoner {reasoner.alpha!r})")
    for name in ("search_every", "chunk_size"):
        mine, theirs = getattr(config, name), getattr(reasoner.config, name)
        if mine != theirs:
            found.append(f"{name} (spec {mine!r}, reasoner {theirs!r})")
    planner = reasoner.planner
    kinds = {HorizonPlanner: "horizon", MCTSPlanner: "paper", MPCPlanner: "cem"}
    kind = next((k for cls, k in kinds.items() if isinstance(planner, cls)), None)
    wanted = spec.planner.type
    family = {"best-of-n": "paper", "mppi": "cem"}.get(wanted, wanted)
    if kind is not None and family != kind:
        found.append(f"planner.type (spec {wanted!r}, reasoner {type(planner).__name__})")
    elif kind == "horizon":
        # the gate left to the value (None) is the one the planner resolved from it
        horizon = spec.planner.horizon.for_value(planner.value)
        found += _differences(horizon, planner.config, "planner.horizon")
    elif kind == "paper":
        found += _differences(spec.planner.search_config(), planner.config, "planner.search")
    elif kind == "cem":
        found += _differences(spec.planner.mpc, planner.config, "planner.mpc")
    if found:
        raise ValueError(
            f"the spec given to save_reasoner describes another reasoner than the one "
            f"saved, in {'; '.join(found)}: pass the spec the reasoner was built from "
            "(or none, for a SpecReasoner)"
        )


def save_reasoner(
    reasoner: VLAReasoner,
    directory: str | Path,
    *,
    spec: ReasonerSpec | dict | None = None,
    task: str | None = None,
) -> None:
    """Save ``reasoner``, built from ``spec`` (default: the one it remembers, see
    :class:`SpecReasoner`) for ``task``, into ``directory``: ``config.json`` and a copy
    of every folder the spec loads (so the saved folder holds no path of the originals).

    A spec that disagrees with the reasoner (:func:`check_spec_matches`) is refused. A
    reasoner built by hand from its parts, without a spec, is read back into one
    (:func:`~vlar_torchrl.reasoner_spec_of.spec_of`: its learned parts saved with theirs).
    ``directory`` may be new, empty, or hold a reasoner saved before: then only what that
    save wrote (its ``config.json``'s ``"files"``) is replaced, the user's other files
    there stay. Any other folder is refused. The new save is written into a sibling
    folder first and moved in by renames, so a failed save leaves the old one whole.
    """
    with tempfile.TemporaryDirectory(prefix="vlar-reasoner-parts-") as scratch:
        remembered = getattr(reasoner, "spec", None)
        if spec is None and remembered is None:  # built by hand: its parts read back
            from vlar_torchrl.reasoner_spec_of import spec_of

            spec, derived_task = spec_of(reasoner, scratch)
            task = task if task is not None else derived_task
        spec = spec if spec is not None else remembered
        task = task if task is not None else getattr(reasoner, "task", None)
        if task is None:
            raise ValueError(
                "this reasoner does not know the task it was built for: build it with "
                "SpecReasoner.from_spec(spec, task, env), or pass task="
            )
        spec = spec if isinstance(spec, ReasonerSpec) else ReasonerSpec.from_dict(spec)
        check_spec_matches(reasoner, spec)
        _save(spec, task, Path(directory))


def _save(spec: ReasonerSpec, task: str, directory: Path) -> None:
    """Write the saved reasoner of ``spec`` for ``task`` into ``directory`` (see
    :func:`save_reasoner`)."""
    directory = Path(directory)
    old = _owned_files(directory)
    if old is None:
        what = "is not a folder" if not directory.is_dir() else "holds files but no saved reasoner"
        raise FileExistsError(
            f"{directory} {what}: save_reasoner writes only into a new or empty folder, "
            "or over a reasoner it saved; choose another folder"
        )
    data = json.loads(json.dumps(spec.to_dict()))  # tuples as lists
    folders = _component_folders(data)
    for name, (_, source) in folders.items():
        if name != "prior" and not Path(source).is_dir():
            raise FileNotFoundError(
                f"the reasoner's {name} folder {source} is gone: it cannot be saved "
                "with the reasoner; restore it or save the component again"
            )
    directory.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.saving-", dir=directory.parent))
    try:
        components: dict[str, str] = {}
        copied: dict[str, str] = {}  # source folder -> its copy (one component may be two)
        for name, (where, source) in folders.items():
            key = str(Path(source).resolve())
            if key not in copied:
                if name == "prior":  # a saved prior, or one fitted on a dataset: saved fitted
                    prior = spec.prior.build(chunk_size=spec.chunk_size or 1)
                    prior.save_pretrained(staging / name)
                else:
                    shutil.copytree(source, staging / name)
                copied[key] = name
            _set(data, where, copied[key])
            components[name] = copied[key]
        files = [REASONER_FILE, *sorted(set(copied.values()))]
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "task": task,
            "spec": data,
            "components": components,
            "files": files,
        }
        (staging / REASONER_FILE).write_text(json.dumps(meta, indent=2))
        _move_in(staging, directory, old)
    finally:
        if staging.exists():
            shutil.rmtree(staging)


def _move_in(staging: Path, directory: Path, old: list[str]) -> None:
    """Make ``directory`` what ``staging`` holds, keeping the entries of ``directory``
    that the earlier save (``old``) did not write: those are moved into ``staging``, then
    ``staging`` takes the folder's place by renames, and only ``old``'s entries are
    deleted."""
    if not directory.exists():
        staging.rename(directory)
        return
    keep = [p for p in directory.iterdir() if p.name not in old]
    clash = [p.name for p in keep if (staging / p.name).exists()]
    if clash:
        raise FileExistsError(
            f"{directory} holds {clash}, which the reasoner's save would write: move "
            "them away, or save into another folder"
        )
    for path in keep:
        path.rename(staging / path.name)
    trash = Path(tempfile.mkdtemp(prefix=f".{directory.name}.old-", dir=directory.parent))
    trash.rmdir()
    directory.rename(trash)
    staging.rename(directory)
    for name in old:
        path = trash / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
    for path in trash.iterdir():  # written between the moves: kept
        path.rename(directory / path.name)
    trash.rmdir()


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
