"""A run's settings (its ``config.json`` as dotted keys) and those that differ between runs.

A run's settings are its ``config.json`` flattened into dotted keys, its ``policy_args``
JSON merged in under ``policy_args.``; the output folder and the options that do not
change outcomes are left out, see :data:`~vlar_torchrl.evaluation.report.DEFAULT_IGNORE`.
A setting a run does not have is :data:`MISSING` (shown ``(unset)``).

Examples:
    >>> a = {"policy": "drifting-expert", "policy_args": '{"position_drift": 0.0}',
    ...      "seed": 0, "num_envs": 4, "env": {"max_steps": 60}, "out": "runs/a"}
    >>> b = dict(a, policy_args='{"position_drift": 0.1}', num_envs=2, out="runs/b")
    >>> flatten_config(b)
    {'policy': 'drifting-expert', 'seed': 0, 'env.max_steps': 60, 'policy_args.position_drift': 0.1}
    >>> varying_settings([a, b])
    ['policy_args.position_drift']
    >>> axis([0.1, MISSING, 0.0, 0.1])
    ([0.1, (unset), 0.0], False)
"""

from __future__ import annotations

import json

from .config import DEFAULT_IGNORE

__all__ = [
    "MISSING",
    "axis",
    "flatten_config",
    "label",
    "same",
    "value_or_none",
    "varying_settings",
]

_UNSET = "(unset)"


class _Missing:
    """A setting that a run's config does not have (e.g. a policy argument left default)."""

    def __repr__(self) -> str:
        return _UNSET


MISSING = _Missing()


def _flatten(prefix: str, value, out: dict) -> None:
    if isinstance(value, dict) and value:
        for k, v in value.items():
            _flatten(f"{prefix}{k}.", v, out)
    else:
        out[prefix[:-1]] = value


def flatten_config(config: dict, ignore=DEFAULT_IGNORE) -> dict:
    """A run's settings as one flat dict of dotted keys.

    ``policy_args`` (a JSON object string) is parsed and merged in under ``policy_args.``;
    nested dicts become dotted keys (``env.max_steps``, ``policy_args.search.num_children``);
    keys in ``ignore`` (or below them) are dropped.
    """
    config = dict(config)
    args = config.pop("policy_args", None)
    if isinstance(args, str):
        try:
            args = json.loads(args) if args.strip() else {}
        except json.JSONDecodeError as err:
            raise ValueError(f"policy_args {args!r} is not valid JSON ({err})")
    flat: dict = {}
    for key, value in config.items():
        _flatten(f"{key}.", value, flat)
    if isinstance(args, dict):
        for key, value in args.items():
            _flatten(f"policy_args.{key}.", value, flat)
    elif args is not None:
        flat["policy_args"] = args
    ignored = tuple(ignore)
    return {
        k: v for k, v in flat.items() if not any(k == i or k.startswith(i + ".") for i in ignored)
    }


def same(a, b) -> bool:
    """Whether two setting values are equal (as JSON, or as Python values)."""
    if a is MISSING or b is MISSING:
        return a is b
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True) or a == b


def varying_settings(configs: list[dict], ignore=DEFAULT_IGNORE) -> list[str]:
    """The (sorted) dotted keys whose values differ across the configs, see
    :func:`flatten_config`; a key that only some configs have differs."""
    flats = [flatten_config(c, ignore) for c in configs]
    keys = sorted({k for f in flats for k in f})
    return [
        k
        for k in keys
        if any(not same(f.get(k, MISSING), flats[0].get(k, MISSING)) for f in flats[1:])
    ]


def label(value) -> str:
    """A setting value as the report shows it."""
    if value is MISSING:
        return _UNSET
    return value if isinstance(value, str) else json.dumps(value)


def value_or_none(settings: dict, key: str):
    """A run's value of a setting, None where it has none (for report.json)."""
    value = settings.get(key, MISSING)
    return None if value is MISSING else value


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def axis(values: list) -> tuple[list, bool]:
    """The distinct values of a setting in plot order, and whether they are numeric."""
    numeric = all(_is_number(v) for v in values)
    distinct: list = []
    for v in values:
        if not any(same(v, d) for d in distinct):
            distinct.append(v)
    if numeric:
        distinct.sort()
    return distinct, numeric
