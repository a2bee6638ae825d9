"""Objects named by an import path ``package.module:attribute`` (policies, benchmarks).

Examples:
    >>> from vlar_torchrl.import_path import import_attribute
    >>> import_attribute("os.path:join", "helper 'os.path:join'").__name__
    'join'
"""

from __future__ import annotations

import importlib

__all__ = ["import_attribute"]


def import_attribute(path: str, what: str):
    """The attribute ``path`` (``module:attribute``) names; a ``ValueError`` naming
    ``what`` (e.g. ``"policy 'pkg.mod:make'"``) if its module or attribute is missing."""
    module_name, _, attr = path.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"cannot import module {module_name!r} of {what}: {err}")
    try:
        return getattr(module, attr)
    except AttributeError:
        raise ValueError(f"module {module_name!r} has no attribute {attr!r} ({what})")
