"""Suite and task names as users write them -> task names: one resolver for every benchmark.

Examples:
    >>> from vlar_torchrl.envs.names import resolve_names
    >>> resolve_names("easy, b,a", {"easy": ("a", "b")}, ("a", "b", "c"), str.strip)
    ['a', 'b']
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Mapping, Sequence

__all__ = ["resolve_names"]


def resolve_names(
    spec: str | list[str] | tuple[str, ...],
    suites: Mapping[str, Sequence[str]],
    tasks: Sequence[str],
    normalise: Callable[[str], str],
    *,
    benchmark: str | None = None,
    empty_hint: str = "",
) -> list[str]:
    """A suite, a task or a comma-separated list of either -> task names, in order,
    without duplicates; an unknown name is a ``ValueError`` listing the valid suites and
    tasks and the closest tasks (``benchmark`` names the benchmark in the message,
    ``empty_hint`` follows "name a suite" when nothing is given)."""
    parts = spec.split(",") if isinstance(spec, str) else list(spec)
    parts = [p.strip() for p in parts if p.strip()]
    of = f" of benchmark {benchmark!r}" if benchmark is not None else ""
    if not parts:
        raise ValueError(f"no task or suite given: name a suite{of}{empty_hint} or a task")
    known = set(tasks)
    out: list[str] = []
    for part in parts:
        if part in suites:
            names = list(suites[part])
        elif normalise(part) in known:
            names = [normalise(part)]
        else:
            close = difflib.get_close_matches(normalise(part), sorted(known), n=3)
            hint = f" Did you mean {', '.join(close)}?" if close else ""
            raise ValueError(
                f"unknown task or suite {part!r}{of}.{hint} Valid suites: "
                f"{', '.join(suites)}. Valid tasks: {', '.join(sorted(known))}."
            )
        out.extend(n for n in names if n not in out)
    return out
