"""One way to save and load every learned component: a folder of ``config.json`` and weights.

:class:`PretrainedMixin` gives a class ``save_pretrained(directory, extra=None)`` and
``from_pretrained(directory, device="cpu")``, in the layout of Hugging Face and LeRobot:

* ``config.json``: ``{"format": ..., "format_version": ..., "config": {...}, ...}``, the
  class's format name (``"vlar_torchrl.<Class>"``), the version of the layout, the
  component's config (a dataclass, as a dict) and whatever else the class or the caller
  (``extra``, e.g. a trainer's held-out metrics) stores;
* the weights (``model.safetensors`` unless the class names another file), a flat dict
  of tensors, written on the CPU.

Loading checks everything it reads and stops with an error naming the file and the fix:
a missing folder or file, corrupt JSON, a folder of another class, a ``format_version``
newer than this code reads, an invalid config, a corrupt or truncated safetensors file,
and tensors missing, unexpected or of the wrong shape. Folders written before
``format_version`` was stored read as version 1.

A class sets :attr:`~PretrainedMixin.pretrained_format`, ``pretrained_name`` and
``pretrained_hint``, and ``config_class`` (its config dataclass). By default the weights
are the ``state_dict`` of :meth:`~PretrainedMixin._pretrained_module` and loading builds
``cls(config, device=device)`` then loads them strictly; a component whose state is not a
``state_dict`` (the KDE prior) overrides :meth:`~PretrainedMixin._pretrained_tensors`,
:meth:`~PretrainedMixin._pretrained_metadata` and :meth:`~PretrainedMixin._from_saved`.

Examples:
    >>> import dataclasses, tempfile, torch
    >>> from torch import nn
    >>> from vlar_torchrl.pretrained import PretrainedMixin, read_pretrained_config
    >>> @dataclasses.dataclass
    ... class LineConfig:
    ...     width: int = 3
    >>> class Line(PretrainedMixin, nn.Module):
    ...     pretrained_format = "doc.Line"
    ...     pretrained_name = "Line"
    ...     pretrained_hint = "save one with Line(...).save_pretrained(folder)"
    ...     config_class = LineConfig
    ...     def __init__(self, config=None, *, device="cpu"):
    ...         super().__init__()
    ...         self.config = config or LineConfig()
    ...         self.layer = nn.Linear(self.config.width, 1, device=device)
    >>> folder = tempfile.mkdtemp() + "/line"
    >>> line = Line()
    >>> line.save_pretrained(folder, extra={"metrics": {"mse": 0.5}})
    >>> again = Line.from_pretrained(folder)
    >>> torch.equal(again.layer.weight, line.layer.weight)
    True
    >>> read_pretrained_config(folder)["format_version"]
    1
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import torch
from torch import nn

from vlar_torchrl.checks import check_device

__all__ = [
    "CONFIG_FILE",
    "PRETRAINED_FORMATS",
    "WEIGHTS_FILE",
    "PretrainedMixin",
    "TensorMismatchError",
    "check_weight_files",
    "read_pretrained_config",
]

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
#: ``config.json``'s ``"format"`` of every class using :class:`PretrainedMixin` that has
#: been imported, and the class
PRETRAINED_FORMATS: dict[str, type] = {}
#: keys of ``config.json`` that the mixin writes itself
_RESERVED = ("format", "format_version")

T = TypeVar("T", bound="PretrainedMixin")


class TensorMismatchError(ValueError):
    """The saved tensors do not fit the saved config (raised by the loading hooks; the
    mixin turns it into an error naming both files)."""

    @classmethod
    def of(cls, missing=(), unexpected=(), wrong_shape=()) -> TensorMismatchError | None:
        """The error listing the tensors missing, unexpected and of the wrong shape (a few
        of each), or None when all three are empty."""
        found = [
            f"{what} {list(items)[:3]}" + (f" and {len(items) - 3} more" if len(items) > 3 else "")
            for what, items in (
                ("missing", missing),
                ("unexpected", unexpected),
                ("wrong shape", wrong_shape),
            )
            if items
        ]
        return cls("; ".join(found)) if found else None


def _article(name: str) -> str:
    return "an" if name[:1].lower() in "aeiou" else "a"


def _folder(directory: str | Path, name: str, hint: str) -> Path:
    directory = Path(directory)
    if directory.is_file():
        raise NotADirectoryError(
            f"{directory} is a file; a saved {name} is a folder (of {CONFIG_FILE} and its "
            f"weights); {hint}"
        )
    if not directory.is_dir():
        raise FileNotFoundError(
            f"no {name} folder at {directory} (so no {CONFIG_FILE} to read); {hint}"
        )
    return directory


def read_pretrained_config(
    directory: str | Path, *, name: str = "component", hint: str = "save it again"
) -> dict[str, Any]:
    """The ``config.json`` of a saved folder, as a dict.

    Args:
        directory: the folder.
        name: what the folder should hold, for the error messages ("prior", ...).
        hint: how to make a valid folder, for the error messages.

    Raises:
        FileNotFoundError: no folder, or no ``config.json`` in it.
        ValueError: the file is not JSON, or not a JSON object.
    """
    path = _folder(directory, name, hint) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"{path.parent} has no {CONFIG_FILE}, so it holds no {name}; {hint}"
        )
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as err:  # JSONDecodeError and UnicodeDecodeError
        raise ValueError(
            f"{path} is not a valid {name} config: the file is corrupt ({err}); {hint}"
        ) from None
    if not isinstance(meta, dict):
        raise ValueError(
            f"{path} is not a valid {name} config: it holds a JSON {type(meta).__name__}, not "
            f"an object; the file is corrupt; {hint}"
        )
    return meta


def check_weight_files(*folders: str | Path) -> None:
    """A ``ValueError`` naming the file where a ``*.safetensors`` file under one of
    ``folders`` is corrupt or truncated (its header, and that the file holds every tensor
    the header lists, read with ``safetensors.safe_open``; the tensors themselves are not
    read). Whoever compares saved parts by content calls it first, so a damaged file is
    named as such, not taken for a part trained again."""
    from safetensors import SafetensorError, safe_open

    for folder in folders:
        for path in sorted(Path(folder).rglob("*.safetensors")):
            try:
                with safe_open(str(path), "pt"):
                    pass
            except (SafetensorError, OSError, ValueError) as err:
                raise ValueError(
                    f"{path} is corrupt or truncated ({err}): restore it, or train (or save) "
                    f"{Path(folder)} again"
                ) from None


def _write_atomic(path: Path, write) -> None:
    """``write(tmp)`` then rename ``tmp`` to ``path``: a crash never leaves half a file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


class PretrainedMixin:
    """``save_pretrained`` / ``from_pretrained`` on safetensors and a JSON config.

    Class attributes:
        pretrained_format: ``config.json``'s ``"format"`` (``"vlar_torchrl.<Class>"``);
            loading refuses a folder of another format.
        pretrained_version: the ``format_version`` written, and the newest one read.
        pretrained_name: what the folder holds, in error messages ("prior").
        pretrained_hint: how to make one, in error messages ("train one with ...").
        config_class: the config dataclass, stored under ``"config"``.
        weights_file: the weights' file name (``model.safetensors``).
    """

    pretrained_format: ClassVar[str]
    pretrained_version: ClassVar[int] = 1
    pretrained_name: ClassVar[str] = "component"
    pretrained_hint: ClassVar[str] = "save it again with save_pretrained"
    config_class: ClassVar[type]
    weights_file: ClassVar[str] = WEIGHTS_FILE

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        fmt = cls.__dict__.get("pretrained_format")
        if fmt is not None:
            PRETRAINED_FORMATS[fmt] = cls

    # ------------------------------------------------------------------ hooks
    def _pretrained_module(self) -> nn.Module:
        """The module whose ``state_dict`` is the weights (default: ``self``)."""
        return self  # type: ignore[return-value]

    def _pretrained_tensors(self) -> dict[str, torch.Tensor]:
        """The tensors to write."""
        return self._pretrained_module().state_dict()

    def _pretrained_metadata(self) -> dict[str, Any]:
        """What ``config.json`` holds besides the format (default: the config)."""
        return {"config": dataclasses.asdict(self.config)}  # type: ignore[attr-defined]

    @classmethod
    def _config_from_metadata(cls, meta: dict[str, Any]):
        """The config of a loaded ``config.json``; ``KeyError``, ``TypeError`` and
        ``ValueError`` mean an invalid config."""
        config = meta["config"]
        if not isinstance(config, dict):
            raise TypeError(f"'config' is a {type(config).__name__}, not an object")
        config = cls.config_class(**config)
        if hasattr(config, "validate"):
            config.validate()
        return config

    @classmethod
    def _new_for_loading(cls: type[T], config, device: torch.device | str) -> T:
        """A fresh instance to load the weights into (default ``cls(config, device=...)``)."""
        return cls(config, device=device)  # type: ignore[call-arg]

    @classmethod
    def _from_saved(
        cls: type[T],
        config,
        meta: dict[str, Any],
        tensors: dict[str, torch.Tensor],
        device: torch.device | str,
    ) -> T:
        """The loaded instance; raises :class:`TensorMismatchError` when ``tensors`` (on the
        CPU) do not fit ``config``. Default: :meth:`_new_for_loading`, then a strict load
        into :meth:`_pretrained_module`."""
        obj = cls._new_for_loading(config, device)
        module = obj._pretrained_module()
        expected = module.state_dict()
        missing = [k for k in expected if k not in tensors]
        unexpected = [k for k in tensors if k not in expected]
        shapes = [
            f"{k} {tuple(tensors[k].shape)} (expected {tuple(v.shape)})"
            for k, v in expected.items()
            if k in tensors and tensors[k].shape != v.shape
        ]
        error = TensorMismatchError.of(missing, unexpected, shapes)
        if error is not None:
            raise error
        module.load_state_dict(tensors, strict=True)
        return obj

    # ------------------------------------------------------------- save / load
    def save_pretrained(self, directory: str | Path, extra: dict[str, Any] | None = None) -> None:
        """Write ``config.json`` and the weights into ``directory`` (made if needed).

        Args:
            directory: the folder; files of an earlier save of this class there are
                replaced, a folder saved by another class is refused (``FileExistsError``).
            extra: more JSON-serialisable entries for ``config.json`` (e.g. metrics).
        """
        from safetensors.torch import save_file

        directory = Path(directory)
        if directory.exists() and not directory.is_dir():
            raise NotADirectoryError(f"{directory} exists and is not a folder")
        self._check_own_folder(directory)
        meta = {"format": self.pretrained_format, "format_version": self.pretrained_version}
        meta.update(self._pretrained_metadata())
        clash = sorted(set(extra or {}) & set(meta))
        if clash:
            raise ValueError(
                f"extra must not set {clash}: save_pretrained writes those keys of "
                f"{CONFIG_FILE} itself; store the values under other keys"
            )
        meta.update(extra or {})
        text = json.dumps(meta, indent=2)  # before writing anything: fails on non-JSON extra
        tensors = {k: v.detach().cpu().contiguous() for k, v in self._pretrained_tensors().items()}
        directory.mkdir(parents=True, exist_ok=True)
        _write_atomic(
            directory / self.weights_file,
            lambda p: save_file(tensors, str(p), metadata={"format": "pt"}),
        )
        _write_atomic(directory / CONFIG_FILE, lambda p: p.write_text(text))

    def _check_own_folder(self, directory: Path) -> None:
        """Refuse a folder whose ``config.json`` is not this class's: saving would
        overwrite another component's (or a saved reasoner's) files. The files of an
        earlier save of this class are replaced, one by one (each written beside, then
        renamed); other files in the folder are never touched."""
        config = directory / CONFIG_FILE
        if not config.is_file():
            return
        try:
            found = json.loads(config.read_text()).get("format")
        except (OSError, ValueError, AttributeError):
            found = "(unreadable)"
        if found != self.pretrained_format:
            raise FileExistsError(
                f"{directory} holds another saved folder ({CONFIG_FILE} of format {found!r}, "
                f"not {self.pretrained_format!r}): saving would overwrite it; choose another "
                "folder"
            )

    @classmethod
    def from_pretrained(cls: type[T], directory: str | Path, *, device="cpu") -> T:
        """Load what :meth:`save_pretrained` wrote into ``directory``, on ``device``."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        name, hint = cls.pretrained_name, cls.pretrained_hint
        device = check_device(device, f"{cls.__name__}.from_pretrained({str(directory)!r})")
        directory = _folder(directory, name, hint)
        config_path, weights_path = directory / CONFIG_FILE, directory / cls.weights_file
        for path in (config_path, weights_path):
            if not path.is_file():
                raise FileNotFoundError(
                    f"{directory} has no {path.name}, so it holds no saved {name}; {hint}"
                )
        meta = read_pretrained_config(directory, name=name, hint=hint)
        found = meta.get("format")
        if found != cls.pretrained_format:
            other = PRETRAINED_FORMATS.get(found) if isinstance(found, str) else None
            load = f"; load it with {other.__name__}.from_pretrained" if other else ""
            raise ValueError(
                f"{directory} does not hold {_article(name)} {name}: its {CONFIG_FILE} "
                f"says format {found!r}, {cls.__name__} reads {cls.pretrained_format!r}{load}"
            )
        version = meta.get("format_version", 1)  # folders of before the version was stored
        if isinstance(version, bool) or not isinstance(version, int) or version < 1:
            raise ValueError(
                f"{config_path} is not a valid {name} config: format_version {version!r} is "
                f"not an integer >= 1; the file is corrupt; {hint}"
            )
        if version > cls.pretrained_version:
            raise ValueError(
                f"{directory} was written by a newer vlar_torchrl ({CONFIG_FILE} has "
                f"format_version {version}; this one reads up to {cls.pretrained_version}): "
                "upgrade vlar_torchrl, or save it again with this version"
            )
        try:
            config = cls._config_from_metadata(meta)
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            reason = f"no {err}" if isinstance(err, KeyError) else str(err)
            raise ValueError(
                f"{config_path} is not a valid {name} config ({reason}): the file is corrupt "
                f"or was edited; {hint}"
            ) from None
        try:
            tensors = load_file(str(weights_path), device="cpu")
        except (SafetensorError, OSError, ValueError, RuntimeError) as err:
            raise ValueError(f"{weights_path} is corrupt or truncated ({err}); {hint}") from None
        try:
            return cls._from_saved(config, meta, tensors, device)
        except TensorMismatchError as err:
            raise ValueError(
                f"the tensors in {weights_path} do not match {config_path} ({err}): the folder "
                f"is corrupt, or its files come from different saves; {hint}"
            ) from None
