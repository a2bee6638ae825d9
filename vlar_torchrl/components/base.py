"""Typed configs of interchangeable components, registered by name, read strictly.

A *kind* of component (a world model, a value, a planner...) is a direct subclass of
:class:`ComponentSpec` naming itself in ``kind``; each *choice* of that kind is a
dataclass registered under a name with the kind's :meth:`~ComponentSpec.register_subclass`
decorator (LeRobot's ``draccus.ChoiceRegistry.register_subclass`` idea, without draccus:
the reading below is strict and its errors name the option). A choice knows its name
(the field ``type``, set by the class, not an argument), so ``dataclasses.asdict`` of a
config is its JSON form ``{"type": name, **options}`` and :meth:`ComponentSpec.from_dict`
reads it back. :func:`decode` reads any dataclass the same way: an unknown key or a value
of the wrong type is a ``ValueError`` naming the key and listing the valid ones, before
anything is built.

Examples:
    >>> from dataclasses import asdict, dataclass
    >>> from vlar_torchrl.components.base import ComponentSpec
    >>> @dataclass
    ... class ColourSpec(ComponentSpec):
    ...     kind = "colour"
    >>> @ColourSpec.register_subclass("grey")
    ... @dataclass
    ... class GreySpec(ColourSpec):
    ...     level: float = 0.5
    >>> ColourSpec.choices()
    ('grey',)
    >>> asdict(GreySpec(level=0.25))
    {'type': 'grey', 'level': 0.25}
    >>> ColourSpec.from_dict({"type": "grey", "level": 1})
    GreySpec(type='grey', level=1.0)
    >>> ColourSpec.from_dict({"type": "grey", "levle": 1})
    Traceback (most recent call last):
    ...
    ValueError: unknown option 'levle' of colour 'grey': the valid ones are type, level
    >>> ColourSpec.from_dict({"type": "grey", "level": "high"}, path="colour")
    Traceback (most recent call last):
    ...
    ValueError: option 'colour.level' must be a number, got 'high'
"""

from __future__ import annotations

import builtins
import dataclasses
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, Union

__all__ = ["ComponentSpec", "decode", "decode_dataclass", "describe"]


@dataclass
class ComponentSpec:
    """Base of the component configs; see the module docstring.

    Attributes:
        type: the name the choice is registered under (set by the class).
    """

    type: str = field(default="", init=False)

    #: the kind's name, set by each kind (a direct subclass)
    kind: ClassVar[str] = ""
    _choices: ClassVar[dict]

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "kind" in cls.__dict__:  # a new kind: its own registry of choices
            cls._choices = {}

    def __post_init__(self):
        self.type = builtins.type(self).choice_name()

    # ------------------------------------------------------------------ registry
    @classmethod
    def register_subclass(cls, name: str):
        """Decorator registering a dataclass subclass of this kind under ``name``."""
        if "_choices" not in cls.__dict__:
            raise TypeError(f"{cls.__name__} is not a kind of component: register on its kind")

        def register(choice: builtins.type) -> builtins.type:
            if not (isinstance(choice, builtins.type) and issubclass(choice, cls)):
                raise TypeError(f"{choice!r} is not a subclass of {cls.__name__}")
            if "__dataclass_fields__" not in choice.__dict__:  # not only inherited
                raise TypeError(f"{choice.__name__} must be a dataclass (put @dataclass below)")
            if name in cls._choices:
                raise ValueError(
                    f"a {cls.kind} named {name!r} is already registered "
                    f"({cls._choices[name].__name__})"
                )
            cls._choices[name] = choice
            choice._choice_name = name
            return choice

        return register

    @classmethod
    def kind_class(cls) -> builtins.type:
        """The kind this class belongs to (the class that holds the registry)."""
        for klass in cls.__mro__:
            if "_choices" in klass.__dict__:
                return klass
        raise TypeError(f"{cls.__name__} belongs to no kind of component")

    @classmethod
    def choices(cls) -> tuple[str, ...]:
        """The registered names of this kind, sorted."""
        return tuple(sorted(cls.kind_class()._choices))

    @classmethod
    def get_known_choices(cls) -> dict[str, builtins.type]:
        """``{name: class}`` of this kind (draccus' name for it)."""
        return dict(cls.kind_class()._choices)

    @classmethod
    def get_choice_class(cls, name: str) -> builtins.type:
        """The class registered under ``name``, or a ``ValueError`` listing the names."""
        kind = cls.kind_class()
        if not isinstance(name, str) or name not in kind._choices:
            raise ValueError(
                f"unknown {kind.kind} {name!r}: choose one of {', '.join(kind.choices())}"
            )
        return kind._choices[name]

    @classmethod
    def choice_name(cls) -> str:
        name = cls.__dict__.get("_choice_name")
        if name is None:
            raise TypeError(
                f"{cls.__name__} is not a registered {cls.kind}: decorate it with "
                f"@{cls.kind_class().__name__}.register_subclass(name)"
            )
        return name

    # ------------------------------------------------------------------ reading
    @classmethod
    def from_dict(cls, data: Any, path: str = "") -> ComponentSpec:
        """The config of ``data``: ``{"type": name, **options}``, or the name alone for
        the defaults; on a registered class, ``"type"`` may be left out."""
        kind = cls.kind_class()
        where = path or kind.kind
        if isinstance(data, str):
            data = {"type": data}
        if not isinstance(data, dict):
            raise ValueError(
                f"option {where!r} must be a JSON object {{'type': one of "
                f"{', '.join(kind.choices())}, ...}} or a name, got {data!r}"
            )
        data = dict(data)
        if "type" in data:
            choice = kind.get_choice_class(data.pop("type"))
            if cls is not kind and not issubclass(choice, cls):
                raise ValueError(f"option {_join(path, 'type')!r} must be {cls.choice_name()!r}")
        elif cls is not kind:
            choice = cls
        else:
            raise ValueError(
                f"option {where!r} needs its 'type': one of {', '.join(kind.choices())}"
            )
        label = f"{kind.kind} {choice.choice_name()!r}"
        return decode_dataclass(choice, data, path, label, extra=("type",))

    def validate(self) -> None:
        """Check the options (subclasses add their checks)."""


# ---------------------------------------------------------------------- decoding
def _join(path: str, key) -> str:
    return f"{path}.{key}" if path else str(key)


def decode_dataclass(cls, data, path: str = "", label: str | None = None, extra: tuple = ()):
    """An instance of the dataclass ``cls`` from the JSON object ``data``, each value read
    by :func:`decode`; an unknown key is a ``ValueError`` listing the valid ones. An
    option ``cls.REMOVED_OPTIONS`` names (``{name: the value it still runs}``), as
    reasoners saved before its removal hold it, is dropped at that value and refused at
    another."""
    label = label or cls.__name__
    if not isinstance(data, dict):
        raise ValueError(
            f"option {path or cls.__name__!r} must be a JSON object of {label} options, "
            f"got {data!r}"
        )
    removed = getattr(cls, "REMOVED_OPTIONS", {})
    for key in [k for k in data if k in removed]:
        if data[key] != removed[key]:
            raise ValueError(
                f"option {_join(path, key)!r} of {label} was removed (it measured no gain): "
                f"only its value {removed[key]!r} remains; drop it"
            )
    data = {k: v for k, v in data.items() if k not in removed}
    settable = [f.name for f in dataclasses.fields(cls) if f.init]
    valid = [*extra, *settable]
    for key in data:
        if key not in settable:
            raise ValueError(
                f"unknown option {_join(path, key)!r} of {label}: the valid ones are "
                f"{', '.join(valid)}"
            )
    for f in dataclasses.fields(cls):
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if f.init and required and f.name not in data:
            raise ValueError(f"option {_join(path, f.name)!r} of {label} is required")
    hints = typing.get_type_hints(cls)
    return cls(**{key: decode(hints[key], value, _join(path, key)) for key, value in data.items()})


def decode(tp, value: Any, path: str = "", *, shown=None):
    """``value`` (parsed JSON) as the type ``tp``: bools, ints, floats, strings, ``None``,
    unions, tuples (from lists), dicts, dataclasses (strictly, by :func:`decode`) and
    component configs (by :meth:`ComponentSpec.from_dict`); a ``ValueError`` naming
    ``path`` otherwise (describing the type as ``shown``, when given)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any or tp is object:
        return value
    if origin is Union or origin is types.UnionType:
        arms = [a for a in args if a is not type(None)]
        if value is None and len(arms) < len(args):
            return None
        if len(arms) == 1:  # X | None: X's own error, which names the nested key
            return decode(arms[0], value, path, shown=shown or tp)
        for arm in arms:
            try:
                return decode(arm, value, path)
            except ValueError:
                continue
        raise _wrong(shown or tp, value, path)
    if isinstance(tp, type) and issubclass(tp, ComponentSpec):
        return tp.from_dict(value, path)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return decode_dataclass(tp, value, path)
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    elif tp is tuple or origin is tuple:
        if isinstance(value, (list, tuple)):
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(decode(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
            if not args:
                return tuple(value)
            if len(args) == len(value):
                return tuple(
                    decode(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value))
                )
    elif tp is list or origin is list:
        if isinstance(value, (list, tuple)):
            if not args:
                return list(value)
            return [decode(args[0], v, f"{path}[{i}]") for i, v in enumerate(value)]
    elif tp is dict or origin is dict:
        if isinstance(value, dict) and all(isinstance(k, str) for k in value):
            if not args:
                return dict(value)
            return {k: decode(args[1], v, _join(path, k)) for k, v in value.items()}
    elif origin is typing.Literal:
        if value in args:
            return value
    else:
        raise TypeError(f"cannot read option {path!r} of type {tp!r}")
    raise _wrong(shown or tp, value, path)


def _wrong(tp, value, path: str) -> ValueError:
    return ValueError(f"option {path!r} must be {describe(tp)}, got {value!r}")


def describe(tp) -> str:
    """``tp`` in words, for error messages."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is Union or origin is types.UnionType:
        words = [describe(a) for a in args if a is not type(None)]
        if len(words) < len(args):
            words.append("null")
        return " or ".join(words)
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if tp is tuple or origin is tuple or tp is list or origin is list:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_plural(describe(args[0]))}"
        return "a list"
    if tp is dict or origin is dict:
        return "a JSON object"
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if isinstance(tp, type) and issubclass(tp, ComponentSpec):
        return f"a {tp.kind_class().kind} config"
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return f"a JSON object of {tp.__name__} options"
    return repr(tp)


def _plural(words: str) -> str:
    for article in ("an ", "a "):
        if words.startswith(article):
            return words[len(article) :] + "s"
    return words
