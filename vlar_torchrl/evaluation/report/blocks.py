"""Success blocks: successes over episodes with their 95% Wilson interval, pooled and shown.

A block is a dict ``successes``, ``episodes``, ``success_rate``, ``ci95`` (and ``errors``
when the run counted them), as ``results.json`` holds per task and overall.

Examples:
    >>> format_cell({"successes": 3, "episodes": 4, "ci95": [0.3006, 0.9544]})
    '75.0% [30.1, 95.4] (3/4)'
    >>> format_cell(pool([block(1, 2, errors=0), block(1, 2, errors=1)]))
    '50.0% [15.0, 85.0] (2/4), 1 error'
"""

from __future__ import annotations

import math

from ..stats import wilson_interval

__all__ = ["block", "format_cell", "from_results", "pool", "rate"]


def block(successes: int, episodes: int, errors: int | None = None) -> dict:
    """The block of ``successes`` over ``episodes``, with its Wilson interval."""
    lo, hi = wilson_interval(successes, episodes)
    out = {
        "successes": successes,
        "episodes": episodes,
        "success_rate": successes / episodes if episodes else None,
        "ci95": [lo, hi],
    }
    if errors is not None:
        out["errors"] = errors
    return out


def from_results(results_block: dict) -> dict:
    """A task or overall block of results.json, with the numbers the report shows."""
    out = block(
        int(results_block["successes"]), int(results_block["episodes"]), results_block.get("errors")
    )
    if "ci95" in results_block:
        out["ci95"] = [float(x) for x in results_block["ci95"]]
    return out


def format_cell(block: dict | None) -> str:
    """``xx.x% [lo, hi] (successes/episodes)`` of a success block, ``-`` for none."""
    if block is None:
        return "-"
    n, s = block["episodes"], block["successes"]
    lo, hi = block["ci95"]
    rate = f"{100 * s / n:.1f}%" if n else "n/a"
    text = f"{rate} [{100 * lo:.1f}, {100 * hi:.1f}] ({s}/{n})"
    if block.get("errors"):
        text += f", {block['errors']} error{'s' if block['errors'] != 1 else ''}"
    return text


def pool(blocks: list[dict]) -> dict | None:
    """The episodes of several blocks as one block; None for no block."""
    if not blocks:
        return None
    errors = [b["errors"] for b in blocks if "errors" in b]
    return block(
        sum(b["successes"] for b in blocks),
        sum(b["episodes"] for b in blocks),
        sum(errors) if errors else None,
    )


def rate(block: dict | None) -> float:
    """Success in percent, NaN for no block or no episode."""
    if block is None or not block["episodes"]:
        return math.nan
    return 100.0 * block["successes"] / block["episodes"]
