"""Why :class:`~vlar_torchrl.reasoner.VLAReasoner`'s search fell back to the proposal.

A planner writes ``fallback`` (one bool per root) when the world model or the value
returned non-finite numbers, or when its time budget ran out before the root was
expanded; the reasoner then executes the base policy's proposal. :func:`record_fallback`
counts those and warns once with the cause and the fix (:func:`fallback_cause`): a value
with NaN weights, say, makes every search fall back, and the reasoner then acts as the
base policy alone.

Examples:
    >>> import torch
    >>> from vlar_torchrl.reasoner_fallback import describe
    >>> from tensordict.nn import TensorDictModule
    >>> describe(TensorDictModule(torch.nn.Linear(2, 1), ["obs"], ["state_value"]))
    'TensorDictModule(Linear)'
    >>> describe(None)
    '(none)'
"""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["describe", "fallback_cause", "record_fallback"]


def record_fallback(
    reasoner, roots: TensorDictBase, stats: TensorDictBase, device
) -> torch.Tensor | None:
    """The planner's ``fallback`` flags ``[R]`` (None if it writes none).

    The searched roots and their fallbacks are counted in ``reasoner.searches`` and
    ``reasoner.fallbacks``; the first fallback whose cause is not the time budget raises
    a ``RuntimeWarning`` naming it (once per reasoner: ``reasoner._warned_fallback``)."""
    fallback = stats.get("fallback", None)
    reasoner.searches += roots.batch_size[0]
    if fallback is None:
        return None
    fallback = fallback.to(device).reshape(-1).bool()
    count = int(fallback.sum())
    reasoner.fallbacks += count
    if count and not reasoner._warned_fallback:
        cause = fallback_cause(reasoner, roots[fallback.to(roots.device)], stats)
        if cause is not None:
            reasoner._warned_fallback = True
            # stacklevel 2: the reasoner's decision that called this
            warnings.warn(cause, RuntimeWarning, stacklevel=2)
    return fallback


def fallback_cause(reasoner, roots: TensorDictBase, stats: TensorDictBase) -> str | None:
    """Why the search fell back at ``roots`` (a message with the fix), or None for a
    time budget that ran out before the root was expanded."""
    planner = reasoner.planner
    value = getattr(planner, "value", None)
    world_model = getattr(planner, "world_model", None)
    then = (
        "so the search falls back to the base policy's action and the reasoner acts as "
        "the base policy alone"
    )
    if isinstance(value, torch.nn.Module) and not reasoner._weights_checked:
        reasoner._weights_checked = True  # once: a large value's scan costs milliseconds
        bad = [
            name
            for name, t in (*value.named_parameters(), *value.named_buffers())
            if t.is_floating_point() and not bool(torch.isfinite(t).all())
        ]
        if bad:
            more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
            return (
                f"the reasoner's value {describe(value)} has non-finite weights "
                f"({', '.join(bad[:3])}{more}): its state values are NaN, {then}; load "
                "a valid value (its saved folder, or train it again with `vlar train "
                "value`) or use the oracle value"
            )
    proposal = roots.get(("reasoner", "proposal"), None)
    if proposal is not None and not bool(torch.isfinite(proposal).all()):
        return (
            f"the base policy {describe(reasoner.base_policy)} proposed non-finite "
            f"actions, {then}; check the base policy's weights and inputs"
        )
    budget = getattr(getattr(planner, "config", None), "time_budget_s", None)
    if budget is not None:
        return None  # a deadline (documented): the best action found so far
    if isinstance(value, TensorDictModuleBase):
        try:
            keys = [k for k in value.in_keys if k in roots.keys(True, True)]
            scored = value(roots.select(*keys).clone()).get("state_value", None)
        except Exception:  # noqa: BLE001 - a diagnosis only; the warning below holds
            scored = None
        if scored is not None and not bool(torch.isfinite(scored).all()):
            return (
                f"the reasoner's value {describe(value)} returns non-finite state "
                f"values, {then}; check the value's weights and inputs, or use the "
                "oracle value"
            )
    return (
        f"the reasoner's world model {describe(world_model)} or value "
        f"{describe(value)} returned non-finite numbers, {then}; check their weights "
        "and inputs"
    )


def describe(module) -> str:
    """A module's class, and the class it wraps (``TensorDictModule(Linear)``)."""
    if module is None:
        return "(none)"
    inner = getattr(module, "module", None)
    name = type(module).__name__
    return f"{name}({type(inner).__name__})" if isinstance(inner, torch.nn.Module) else name
