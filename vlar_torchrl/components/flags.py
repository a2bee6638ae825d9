"""The reasoner's options as nested typed flags: ``vlar eval --policy reasoner
--reasoner.alpha 0.3 --reasoner.horizon.continuation 24``.

:class:`ReasonerFlags` holds the fields of
:class:`~vlar_torchrl.components.ReasonerPolicyArgs`, and its nested ``search``,
``horizon`` and ``mpc`` the fields of :class:`~vlar_torchrl.search.MCTSConfig`,
:class:`~vlar_torchrl.search.horizon.HorizonConfig` and
:class:`~vlar_torchrl.search.mpc.MPCConfig`, each typed as there and ``None`` (not given)
by default, so tyro turns them into flags that check their types. The classes are built
from those configs' fields, so a new option is a flag as soon as it is a field (written
by hand it would be a second copy of every option). :func:`flag_options` gives the
options that were set, as the JSON object of ``--policy-args``; the evaluation merges
them over it (a flag wins) before the run is checked and saved, so ``config.json``
stores one object of options, whichever way they were given. The free-form
``base_args`` and ``rollout_policy_args`` stay JSON only.

Examples:
    >>> flags = ReasonerFlags(alpha=0.3, horizon=HorizonFlags(continuation=24))
    >>> flag_options(flags)
    {'alpha': 0.3, 'horizon': {'continuation': 24}}
    >>> merge_options({"prior": "runs/prior", "horizon": {"horizon": 4}}, flag_options(flags))
    {'prior': 'runs/prior', 'horizon': {'horizon': 4, 'continuation': 24}, 'alpha': 0.3}
    >>> flag_options(ReasonerFlags())
    {}
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import typing
from typing import Annotated, Any

import tyro

from vlar_torchrl.search import MCTSConfig
from vlar_torchrl.search.horizon import HorizonConfig
from vlar_torchrl.search.mpc import MPCConfig

from .policy_args import ReasonerPolicyArgs

__all__ = [
    "HorizonFlags",
    "MPCFlags",
    "ReasonerFlags",
    "SearchFlags",
    "flag_options",
    "merge_options",
]

#: the nested option objects, and the config whose fields they hold
NESTED = {"search": MCTSConfig, "horizon": HorizonConfig, "mpc": MPCConfig}
#: options that are free-form JSON objects (a factory's keyword arguments): no flags
JSON_ONLY = ("base_args", "rollout_policy_args")


def attribute_docs(config: type) -> dict[str, str]:
    """``{field: its text}`` from the ``Attributes:`` section of ``config``'s docstring
    (each flag's help, so ``vlar eval --help`` says what an option means)."""
    docs, name, inside = {}, None, False
    for line in inspect.cleandoc(config.__doc__ or "").splitlines():
        if line.strip() == "Attributes:":
            inside = True
            continue
        if not inside:
            continue
        if line and not line.startswith(" "):  # the next section
            break
        match = re.match(r"^ {4}(\w+): (.*)$", line)
        if match:
            name = match.group(1)
            docs[name] = match.group(2)
        elif name is not None and line.strip():
            docs[name] += " " + line.strip()
    return docs


def _optional_fields(config: type, skip: tuple = ()) -> list:
    hints, docs = typing.get_type_hints(config), attribute_docs(config)
    return [
        (
            f.name,
            Annotated[hints[f.name] | None, tyro.conf.arg(help=docs.get(f.name))],
            dataclasses.field(default=None),
        )
        for f in dataclasses.fields(config)
        if f.init and f.name not in skip
    ]


def _flags_class(name: str, config: type, doc: str) -> type:
    cls = dataclasses.make_dataclass(name, _optional_fields(config))
    cls.__doc__ = doc
    cls.__module__ = __name__
    return cls


SearchFlags = _flags_class("SearchFlags", MCTSConfig, "Options of Algorithm 1's tree.")
HorizonFlags = _flags_class("HorizonFlags", HorizonConfig, "Options of the horizon search.")
MPCFlags = _flags_class("MPCFlags", MPCConfig, "Options of TorchRL's CEM / MPPI planners.")
_NESTED_FLAGS = {"search": SearchFlags, "horizon": HorizonFlags, "mpc": MPCFlags}

ReasonerFlags = dataclasses.make_dataclass(
    "ReasonerFlags",
    [
        *_optional_fields(ReasonerPolicyArgs, skip=(*JSON_ONLY, *NESTED)),
        *[
            (key, flags, dataclasses.field(default_factory=flags))
            for key, flags in _NESTED_FLAGS.items()
        ],
    ],
)
ReasonerFlags.__doc__ = (
    "The reasoner policy's options as flags (``--reasoner.FIELD``); unset ones are None."
)
ReasonerFlags.__module__ = __name__


def flag_options(flags) -> dict[str, Any]:
    """The options set in ``flags`` (a :class:`ReasonerFlags`, or one of its nested
    flags), as a JSON object."""
    found = {}
    for f in dataclasses.fields(flags):
        value = getattr(flags, f.name)
        if dataclasses.is_dataclass(value):
            value = flag_options(value) or None
        elif isinstance(value, tuple):
            value = list(value)  # as JSON holds it
        if value is not None:
            found[f.name] = value
    return found


def merge_options(options: dict, flags: dict) -> dict:
    """``options`` with ``flags`` over them: a nested object is merged key by key."""
    merged = dict(options)
    for key, value in flags.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge_options(merged[key], value)
        else:
            merged[key] = value
    return merged
