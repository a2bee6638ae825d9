"""Side-by-side success of several evaluation runs of the same tasks and seeds.

Examples:
    >>> base = {"tasks": {"reach-v3": {"episodes": 4, "successes": 1}},
    ...         "overall": {"episodes": 4, "successes": 1}}
    >>> ours = {"tasks": {"reach-v3": {"episodes": 4, "successes": 3}},
    ...         "overall": {"episodes": 4, "successes": 3}}
    >>> print(comparison_table({"base": base, "reasoner": ours}))
    task      episodes   base  reasoner  difference
    -----------------------------------------------
    reach-v3         4  25.0%     75.0%      +50.0%
    -----------------------------------------------
    overall          4  25.0%     75.0%      +50.0%
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from .mcap_log import read_episodes

__all__ = ["comparison_table", "load_results", "paired_outcomes", "sign_test_p"]


def load_results(run_dir: str | Path) -> dict:
    """The ``results.json`` of an evaluation run folder."""
    path = Path(run_dir) / "results.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: is {run_dir} a finished `vlar eval` run?")
    return json.loads(path.read_text())


def comparison_table(results: dict[str, dict]) -> str:
    """Success per task of each named run, and the last run minus the first."""
    names = list(results)
    if not names:
        raise ValueError("nothing to compare")
    tasks = list(results[names[0]]["tasks"])
    for name in names[1:]:
        if list(results[name]["tasks"]) != tasks:
            raise ValueError(f"run {name!r} has other tasks than {names[0]!r}")

    def rate(block):
        return 100.0 * block["successes"] / block["episodes"] if block["episodes"] else float("nan")

    header = ["task", "episodes", *names] + (["difference"] if len(names) > 1 else [])
    rows = [header]
    blocks = [(t, [results[n]["tasks"][t] for n in names]) for t in tasks]
    blocks.append(("overall", [results[n]["overall"] for n in names]))
    for task, per_run in blocks:
        counts = {b["episodes"] for b in per_run}
        episodes = str(per_run[0]["episodes"]) if len(counts) == 1 else "/".join(map(str, counts))
        row = [task, episodes] + [f"{rate(b):.1f}%" for b in per_run]
        if len(names) > 1:
            row.append(f"{rate(per_run[-1]) - rate(per_run[0]):+.1f}%")
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    lines = [
        "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
        for r in rows
    ]
    lines.insert(1, "-" * len(lines[0]))
    lines.insert(len(lines) - 1, "-" * len(lines[0]))
    return "\n".join(lines)


def sign_test_p(fixed: int, broken: int) -> float:
    """Two-sided exact sign (McNemar) test of paired episodes that changed outcome.

    Under "no difference" each changed episode is as likely to be fixed as broken, so the
    count fixed is Binomial(fixed + broken, 1/2); this is the probability of a split at
    least as uneven.
    """
    n = fixed + broken
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(fixed, broken) + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def paired_outcomes(base_dir: str | Path, other_dir: str | Path) -> dict:
    """Episodes of two runs paired by (task, episode index), i.e. by layout seed.

    Returns ``pairs`` (episodes in both runs), ``fixed`` (failed in the base run,
    succeeded in the other), ``broken`` (the reverse) and the sign test's ``p``.
    """
    base = {(e["task"], e["episode_index"]): e for e in read_episodes(Path(base_dir) / "eval.mcap")}
    other = {
        (e["task"], e["episode_index"]): e for e in read_episodes(Path(other_dir) / "eval.mcap")
    }
    common = sorted(set(base) & set(other))
    for key in common:
        if base[key]["episode_seed"] != other[key]["episode_seed"]:
            raise ValueError(
                f"episode {key} ran seed {base[key]['episode_seed']} in {base_dir} but "
                f"{other[key]['episode_seed']} in {other_dir}: run both with the same --seed"
            )
    fixed = sum(1 for k in common if other[k]["success"] and not base[k]["success"])
    broken = sum(1 for k in common if base[k]["success"] and not other[k]["success"])
    return {"pairs": len(common), "fixed": fixed, "broken": broken, "p": sign_test_p(fixed, broken)}
