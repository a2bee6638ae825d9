"""The summary of an evaluation run: ``results.json``'s numbers and ``vlar eval``'s table.

Per task and overall: success with its 95% Wilson interval, episodes that failed to run,
mean length, steps per second, and, for the reasoner, the searched decisions and the
searches that fell back to the base policy's action (``("reasoner", "search",
"fallback")``, counted per episode from its search records as ``vlar inspect`` reads
them). A search that falls back executes the base policy's action: a value with NaN
weights makes every search fall back and the reasoner acts as its base alone, which
:func:`fallback_warning` says in one line.

Examples:
    >>> episodes = [
    ...     {"task": "reach-v3", "success": True, "length": 40, "wall_time_s": 1.0,
    ...      "searches": 40, "fallbacks": 40},
    ...     {"task": "reach-v3", "success": False, "length": 0, "wall_time_s": 0.0,
    ...      "error": "killed"},
    ... ]
    >>> result = summarise(episodes, ["reach-v3"])
    >>> result["overall"]["searches"], result["overall"]["fallbacks"]
    (40, 40)
    >>> print(format_table(result))
    task      episodes  success       95% CI  mean length  steps/s  errors  searches  fallbacks
    -------------------------------------------------------------------------------------------
    reach-v3         2    50.0%  [9.5, 90.5]         40.0       40       1        40         40
    -------------------------------------------------------------------------------------------
    overall          2    50.0%  [9.5, 90.5]         40.0       40       1        40         40
    errors: 1 episode(s) of reach-v3 failed to run: killed
    >>> print(fallback_warning(result))  # doctest: +ELLIPSIS
    vlar: warning: the search fell back ... in 40 of 40 searches (reach-v3: 40/40), ...
"""

from __future__ import annotations

from .stats import wilson_interval
from .tables import text_table

__all__ = [
    "error_causes",
    "fallback_warning",
    "format_error_causes",
    "format_table",
    "search_counts",
    "summarise",
]


def search_counts(records: list[dict]) -> dict:
    """``{"searches", "fallbacks"}`` of one episode's search records
    (:func:`~vlar_torchrl.evaluation.search_log.search_records`, or its ``/search``
    messages): the searched decisions, and those that fell back to the proposal."""
    return {
        "searches": len(records),
        "fallbacks": sum(bool(r.get("fallback")) for r in records),
    }


def summarise(episodes: list[dict], tasks: list[str]) -> dict:
    """Per-task and overall success (95% Wilson interval), length, speed, and the
    reasoner's searches and fallbacks (0 for a policy that does not search, and for
    episodes logged before they were counted)."""

    def block(eps: list[dict]) -> dict:
        n = len(eps)
        wins = sum(e["success"] for e in eps)
        lo, hi = wilson_interval(wins, n)
        ran = [e for e in eps if not e.get("error")]  # a failed job ran no steps
        steps = sum(e["length"] for e in ran)
        seconds = sum(e["wall_time_s"] for e in ran)
        return {
            "episodes": n,
            "successes": wins,
            "success_rate": wins / n if n else float("nan"),
            "ci95": [lo, hi],
            "errors": sum(1 for e in eps if e.get("error")),
            "mean_length": steps / len(ran) if ran else float("nan"),
            "steps_per_second": steps / seconds if seconds else float("nan"),
            "searches": sum(int(e.get("searches") or 0) for e in ran),
            "fallbacks": sum(int(e.get("fallbacks") or 0) for e in ran),
        }

    per_task = {t: block([e for e in episodes if e["task"] == t]) for t in tasks}
    return {"tasks": per_task, "overall": block(episodes), "error_causes": error_causes(episodes)}


def error_causes(episodes: list[dict]) -> list[dict]:
    """The distinct reasons of the episodes that failed to run (``"error"``), most
    frequent first: ``{"cause", "episodes", "tasks"}`` each, the cause on one line."""
    causes: dict[str, dict] = {}
    for e in episodes:
        if not e.get("error"):
            continue
        cause = " ".join(str(e["error"]).split())
        entry = causes.setdefault(cause, {"cause": cause, "episodes": 0, "tasks": []})
        entry["episodes"] += 1
        if e.get("task") not in entry["tasks"]:
            entry["tasks"].append(e.get("task"))
    return sorted(causes.values(), key=lambda c: -c["episodes"])


def format_error_causes(causes: list[dict], width: int = 300) -> list[str]:
    """One line per distinct cause of :func:`error_causes`."""
    lines = []
    for c in causes:
        cause = c["cause"] if len(c["cause"]) <= width else c["cause"][: width - 3] + "..."
        tasks = ", ".join(str(t) for t in c["tasks"])
        lines.append(f"errors: {c['episodes']} episode(s) of {tasks} failed to run: {cause}")
    return lines


def format_table(result: dict) -> str:
    """``vlar eval``'s table: the errors column only when a job failed (and below the
    table one line per distinct reason), the searches and fallbacks columns only when
    the policy searched."""
    overall = result["overall"]
    errors = bool(overall.get("errors"))
    searched = bool(overall.get("searches"))
    rows = [("task", "episodes", "success", "95% CI", "mean length", "steps/s")]
    rows[0] += ("errors",) * errors + ("searches", "fallbacks") * searched
    items = list(result["tasks"].items()) + [("overall", overall)]
    for name, r in items:
        lo, hi = r["ci95"]
        rows.append(
            (
                name,
                str(r["episodes"]),
                f"{100 * r['success_rate']:.1f}%",
                f"[{100 * lo:.1f}, {100 * hi:.1f}]",
                f"{r['mean_length']:.1f}",
                f"{r['steps_per_second']:.0f}",
            )
            + (str(r.get("errors", 0)),) * errors
            + (str(r.get("searches", 0)), str(r.get("fallbacks", 0))) * searched
        )
    table = text_table(rows[0], rows[1:], total=True)
    return "\n".join([table, *format_error_causes(result.get("error_causes") or [])])


def fallback_warning(result: dict) -> str | None:
    """One line when more than half the searches of a task fell back to the base
    policy's action (the reasoner then acted mostly as its base alone), else None."""
    bad = [
        (task, r["fallbacks"], r["searches"])
        for task, r in result["tasks"].items()
        if r.get("searches") and r.get("fallbacks", 0) * 2 > r["searches"]
    ]
    if not bad:
        return None
    overall = result["overall"]
    where = ", ".join(f"{task}: {f}/{s}" for task, f, s in bad)
    return (
        f"vlar: warning: the search fell back to the base policy's action in "
        f"{overall['fallbacks']} of {overall['searches']} searches ({where}), so the "
        "reasoner acted as the base policy alone there; the reasoner's RuntimeWarning "
        "names the cause (a value with NaN weights, a world model or value returning "
        "non-finite numbers, a time budget too short for one expansion) and `vlar "
        "inspect` shows the searches"
    )
