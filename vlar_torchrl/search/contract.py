"""The planner contract: what :class:`~vlar_torchrl.reasoner.VLAReasoner` needs of a
planner, and the search statistics every planner writes.

* :class:`Planner` is the ``typing.Protocol`` (runtime checkable) of a planner the
  reasoner drives: ``search(roots) -> (action, stats)``, ``empty_stats(batch)``, the
  world model, the action's shape, the state keys it reads, ``acts_by`` (``"action"``:
  the returned action is blended into the base policy's by eq. 1; ``"correction"``: a
  correction held for ``horizon`` closed-loop steps, see :class:`CorrectionPlanner`) and
  ``default_alpha`` (eq. 1's alpha when the reasoner is given none). As a TensorDict
  module, ``planner(td)`` reads the roots and writes ``action_key`` and ``stats_key``.
* :class:`SearchStats` is the ``@tensorclass`` of the statistics of one decision per
  root, written under ``("reasoner", "search")``: the one list of their keys, shapes and
  dtypes. :func:`empty_search_stats` builds them for unsearched roots,
  :func:`search_stats` for searched ones (a ``TensorDict`` of the same layout), and
  :func:`check_search_stats` validates any planner's against the list. The readers
  (:func:`~vlar_torchrl.evaluation.search_log.search_records`, the MCAP schema) take the
  keys from :data:`CHILD_FIELDS` and :data:`ROOT_FIELDS`.

Examples:
    >>> import torch
    >>> from vlar_torchrl.search import SearchStats, check_search_stats, empty_search_stats
    >>> stats = empty_search_stats(2, 3, (4,), "cpu")  # 2 roots, 3 root children
    >>> stats["child_q"].shape, stats["chosen"].tolist()
    (torch.Size([2, 3]), [-1, -1])
    >>> checked = check_search_stats(stats, num_children=3, action_shape=(4,))
    >>> isinstance(checked, SearchStats), checked.child_action.shape
    (True, torch.Size([2, 3, 4]))
    >>> check_search_stats(stats.exclude("fallback"))
    Traceback (most recent call last):
    ...
    ValueError: the search statistics lack 'fallback' (every planner writes it)
    >>> [f.record for f in CHILD_FIELDS]
    ['action', 'q', 'count', 'visits', 'value', 'log_prior']
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Protocol, runtime_checkable

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, tensorclass

__all__ = [
    "CHILD_FIELDS",
    "FIELD",
    "FIELDS",
    "OPTIONAL_FIELDS",
    "ROOT_FIELDS",
    "CorrectionPlanner",
    "Planner",
    "SearchStats",
    "StatField",
    "check_search_stats",
    "empty_search_stats",
    "search_stats",
]


def _stat(dims: tuple, dtype: torch.dtype, record: str | None = None, optional: bool = False):
    """A field of :class:`SearchStats`: its dims after the batch ``[*B]`` (``"k"``: the
    root children, ``"action"``: the action's shape, ``"frame"``: an image ``[C, H, W]``),
    its dtype, and its name in the search records (``None``: not recorded)."""
    meta = {"dims": dims, "dtype": dtype, "record": record, "optional": optional}
    if optional:
        return dataclasses.field(default=None, metadata=meta)
    return dataclasses.field(metadata=meta)


@tensorclass
class SearchStats:
    """The statistics of one decision per root, ``[*B]`` (the only list of their keys).

    Every planner writes the required fields (MCTS as Algorithm 1 runs it, the horizon
    search, TorchRL's CEM and MPPI as one "child": their plan), some the optional ones.
    Shapes are after the roots' batch ``[*B]``; ``k`` is the number of root children.

    Attributes:
        child_action: ``[k, *action_shape]`` float32, the action of each root child (the
            horizon search: its first corrected action ``clip(proposal + c)``).
        child_q: ``[k]`` float32, Q of eq. 4.
        child_count: ``[k]`` float32, prior count plus visits.
        child_visits: ``[k]`` float32, real visits by selection (eq. 5).
        child_value: ``[k]`` float32, the value of the child's state.
        child_log_prior: ``[k]`` float32, its log density under the prior.
        chosen: ``[]`` int64, index of the returned root child, -1 on fallback or when
            no search ran.
        fallback: ``[]`` bool, no usable search result: the proposal is returned.
        expansions: ``[]`` int64, expansions (CEM, MPPI: iterations) made.
        time_s: ``[]`` float64, the whole decision's wall-clock time.
        model_time_s: ``[]`` float64, the part of it spent in the world model.
        value_time_s: ``[]`` float64, the part spent in the value.
        child_correction: optional, ``[k, *action_shape]`` float32, the horizon search's
            correction of each root child.
        world_model_steps: optional, ``[]`` int64, world-model steps the horizon search
            made.
        chosen_image: optional, ``[C, H, W]`` uint8, the imagined frame of the returned
            root child (zeros on fallback).
        child_image: optional, ``[k, C, H, W]`` uint8, every root child's frame.
    """

    child_action: torch.Tensor = _stat(("k", "action"), torch.float32, "action")
    child_q: torch.Tensor = _stat(("k",), torch.float32, "q")
    child_count: torch.Tensor = _stat(("k",), torch.float32, "count")
    child_visits: torch.Tensor = _stat(("k",), torch.float32, "visits")
    child_value: torch.Tensor = _stat(("k",), torch.float32, "value")
    child_log_prior: torch.Tensor = _stat(("k",), torch.float32, "log_prior")
    chosen: torch.Tensor = _stat((), torch.int64, "chosen")
    fallback: torch.Tensor = _stat((), torch.bool, "fallback")
    expansions: torch.Tensor = _stat((), torch.int64, "expansions")
    time_s: torch.Tensor = _stat((), torch.float64, "time_s")
    model_time_s: torch.Tensor = _stat((), torch.float64, "model_time_s")
    value_time_s: torch.Tensor = _stat((), torch.float64, "value_time_s")
    child_correction: torch.Tensor | None = _stat(("k", "action"), torch.float32, optional=True)
    world_model_steps: torch.Tensor | None = _stat((), torch.int64, optional=True)
    chosen_image: torch.Tensor | None = _stat(("frame",), torch.uint8, optional=True)
    child_image: torch.Tensor | None = _stat(("k", "frame"), torch.uint8, optional=True)


class StatField(NamedTuple):
    """One field of :class:`SearchStats`: its key, dims after ``[*B]``, dtype, record
    name (``None``: not in the search records) and whether every planner writes it."""

    name: str
    dims: tuple
    dtype: torch.dtype
    record: str | None
    optional: bool


#: every field of :class:`SearchStats`, in the order planners write them
FIELDS: tuple[StatField, ...] = tuple(
    StatField(f.name, **f.metadata) for f in dataclasses.fields(SearchStats)
)
#: the fields by name
FIELD = {f.name: f for f in FIELDS}
#: the per-child fields of the search records (``[*B, k, ...]``), in record order
CHILD_FIELDS = tuple(f for f in FIELDS if f.record and f.dims[:1] == ("k",))
#: the per-root fields of the search records (``[*B]``), in record order
ROOT_FIELDS = tuple(f for f in FIELDS if f.record and f.dims == ())
#: the fields only some planners write
OPTIONAL_FIELDS = tuple(f for f in FIELDS if f.optional)
_REQUIRED = tuple(f for f in FIELDS if not f.optional)


def search_stats(batch: int, device, **values: torch.Tensor) -> TensorDict:
    """The statistics of ``batch`` searched roots as a ``TensorDict`` ``[batch]``, their
    keys in :class:`SearchStats`'s order: every required field, and optional ones given.

    A missing required field or an unknown one is a ``ValueError``.
    """
    missing = [f.name for f in _REQUIRED if f.name not in values]
    unknown = [name for name in values if name not in FIELD]
    if missing or unknown:
        raise ValueError(
            f"search statistics: missing {missing}, unknown {unknown}; the fields are "
            f"{', '.join(FIELD)} (SearchStats)"
        )
    ordered = {f.name: values[f.name] for f in FIELDS if f.name in values}
    return TensorDict(ordered, batch_size=[batch], device=device)


def empty_search_stats(batch: int, num_children: int, action_shape, device) -> TensorDict:
    """The statistics of ``batch`` roots that were not searched (``chosen`` -1, zeros),
    with ``num_children`` root children: the required fields of :class:`SearchStats`, so
    searched and unsearched steps stack in a rollout."""
    sizes = {"k": (num_children,), "action": tuple(action_shape)}
    values = {}
    for f in _REQUIRED:
        shape = (batch, *[n for dim in f.dims for n in sizes[dim]])
        values[f.name] = torch.zeros(shape, dtype=f.dtype, device=device)
    values["chosen"] = torch.full((batch,), -1, dtype=torch.long, device=device)
    return TensorDict(values, batch_size=[batch], device=device)


def check_search_stats(
    stats: TensorDictBase,
    *,
    num_children: int | None = None,
    action_shape: tuple | None = None,
) -> SearchStats:
    """``stats`` (a planner's, any batch ``[*B]``) as a :class:`SearchStats`, after
    checking it against the fields: every required key present, no unknown key, each
    field's dtype, and its shape ``[*B, *dims]`` (``k`` and the action's shape checked
    when given, and the same across fields). A ``ValueError`` names the first problem."""
    keys = set(stats.keys())
    for f in _REQUIRED:
        if f.name not in keys:
            raise ValueError(f"the search statistics lack {f.name!r} (every planner writes it)")
    unknown = sorted(keys - set(FIELD))
    if unknown:
        raise ValueError(f"unknown search statistics {unknown}; the fields are {', '.join(FIELD)}")
    batch = tuple(stats.batch_size)
    seen: dict[str, tuple] = {}
    if num_children is not None:
        seen["k"] = (num_children,)
    if action_shape is not None:
        seen["action"] = tuple(action_shape)
    for f in FIELDS:
        if f.name not in keys:
            continue
        value = stats.get(f.name)
        if value.dtype != f.dtype:
            raise ValueError(f"search statistic {f.name!r} must be {f.dtype}, got {value.dtype}")
        shape = tuple(value.shape)
        if shape[: len(batch)] != batch:
            raise ValueError(f"search statistic {f.name!r} has shape {shape}, not [*{batch}, ...]")
        rest = shape[len(batch) :]
        for dim in f.dims:
            size = {"k": 1, "frame": 3}.get(dim, len(seen.get(dim, rest)))
            part, rest = rest[:size], rest[size:]
            if dim in seen and part != seen[dim]:
                raise ValueError(
                    f"search statistic {f.name!r} has shape {shape}: its {dim!r} dims "
                    f"{part} differ from {seen[dim]}"
                )
            seen.setdefault(dim, part)
        if rest:
            raise ValueError(f"search statistic {f.name!r} has shape {shape}: extra dims {rest}")
    return SearchStats.from_tensordict(stats.select(*keys))


@runtime_checkable
class Planner(Protocol):
    """What :class:`~vlar_torchrl.reasoner.VLAReasoner` needs of a planner.

    Attributes:
        world_model: the ``ModelBasedEnvBase`` (batch size ``()``) it searches in; the
            reasoner clips to its action spec unless given one.
        action_shape: the shape of one root's action (a chunk's ``[H, A]`` in chunk mode).
        state_keys: the entries of the roots it reads (the world model's state).
        in_keys, out_keys: as a TensorDict module.
        action_key, stats_key: where ``planner(td)`` writes the action and the
            :class:`SearchStats`.
        acts_by: ``"action"`` (the reasoner blends the returned action by eq. 1) or
            ``"correction"`` (a :class:`CorrectionPlanner`).
        default_alpha: eq. 1's alpha when the reasoner's config gives none.
    """

    world_model: Any
    action_shape: tuple
    state_keys: list
    in_keys: list
    out_keys: list
    action_key: NestedKey
    stats_key: NestedKey
    acts_by: str
    default_alpha: float

    def search(self, roots: TensorDictBase) -> tuple[torch.Tensor, TensorDictBase]:
        """From the ``[B]`` roots (the state keys, ``("reasoner", "proposal")`` and
        ``("reasoner", "rng_key")``): the action ``[B, *action_shape]`` and the
        :class:`SearchStats` ``[B]`` as a ``TensorDict``."""
        ...

    def empty_stats(self, batch: int) -> TensorDictBase:
        """The statistics of ``batch`` unsearched roots: the keys and shapes ``search``
        writes."""
        ...

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``search`` on the roots of ``tensordict`` (any batch), written back into it."""
        ...


@runtime_checkable
class CorrectionPlanner(Planner, Protocol):
    """A planner with ``acts_by == "correction"``: ``search`` returns a correction ``c``
    that the reasoner adds to the base policy's closed-loop actions for the next
    ``horizon`` steps (it also reads ``("reasoner", "correction")``, the one executed so
    far).

    Attributes:
        horizon: H, the control steps a correction is held for.
        world_model_steps_per_control_step: the most world-model steps a decision makes,
            over the H steps it serves.
    """

    horizon: int
    world_model_steps_per_control_step: float
