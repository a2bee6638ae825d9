"""The base policy's state, handed back by :class:`~vlar_torchrl.reasoner.VLAReasoner`.

A stateful base policy (LeRobot's action queue, a ``MultiStepActorWrapper``'s cache and
counter) keeps its state in the tensordict it runs on. The reasoner runs it on a shallow
copy or on some rows only, so what it wrote must be copied back to the caller's
tensordict, or the base restarts at every step.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from vlar_torchrl.reasoner_state import base_state, snapshot
    >>> td = TensorDict({"obs": torch.zeros(3, 2), "queue": torch.zeros(3)}, [3])
    >>> before = snapshot(td)
    >>> rows = torch.tensor([1])
    >>> called = td[rows]
    >>> called["queue"] = torch.ones(1)
    >>> called["action"] = torch.ones(1, 2)
    >>> out = base_state(td, called, before, rows, declared=("queue",), own=("action",))
    >>> sorted(out.keys()), out["queue"].tolist()
    (['queue'], [0.0, 1.0, 0.0])
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import NestedKey, TensorDictBase

__all__ = ["base_state", "snapshot"]


def snapshot(td: TensorDictBase) -> dict:
    """The tensors of ``td`` by key (references, no copy), before the base policy runs."""
    return {key: td.get(key) for key in td.keys(True, True)}


def base_state(
    td: TensorDictBase,
    called: TensorDictBase,
    before: dict,
    rows: torch.Tensor | None,
    *,
    declared: Iterable[NestedKey],
    own: Iterable[NestedKey],
) -> TensorDictBase:
    """What the base policy wrote, as a tensordict of ``td``'s batch size.

    ``called`` is the tensordict the base ran on (``td`` itself, a shallow copy, or the
    rows ``rows`` of ``td``), ``before`` the :func:`snapshot` of ``td`` taken before it
    ran, ``declared`` the base's ``out_keys`` and ``own`` the reasoner's (it writes
    those itself). The entries kept are those the base created, those it declares, and
    (on all rows) those whose tensor it replaced; ``("reasoner", ...)`` entries are left
    out. On some rows, the other rows keep their former values (zeros for an entry they
    do not have)."""
    declared_keys = set()
    for key in declared:
        declared_keys.add(key if isinstance(key, str) or len(key) > 1 else key[0])
    own = set(own)
    out = td.empty()
    for key in called.keys(True, True):
        if key in own or (not isinstance(key, str) and key[0] == "reasoner"):
            continue
        value = called.get(key)
        old = before.get(key)
        if rows is not None and not isinstance(value, torch.Tensor):
            continue  # a string the base copied through: nothing to scatter
        if old is not None and key not in declared_keys and (rows is not None or value is old):
            continue
        if rows is not None:
            if old is not None and old.shape[1:] == value.shape[1:]:
                full = old.clone()
            else:
                full = torch.zeros(
                    td.batch_size[0], *value.shape[1:], dtype=value.dtype, device=value.device
                )
            full[rows] = value
            value = full
        out.set(key, value)
    return out
