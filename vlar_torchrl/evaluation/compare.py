"""Side-by-side success of several evaluation runs of the same tasks and seeds.

:func:`comparison_table` draws success per task of each run (what the main job writes to
``comparison.txt``), :func:`paired_outcomes` pairs two run folders episode by episode
(see :mod:`vlar_torchrl.evaluation.pairing` for the rule, errored episodes included).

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

from pathlib import Path

from .mcap_log import read_episodes
from .pairing import pair_episodes, sign_test_p
from .tables import text_table

__all__ = ["comparison_table", "paired_outcomes", "sign_test_p"]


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
    rows = []
    blocks = [(t, [results[n]["tasks"][t] for n in names]) for t in tasks]
    blocks.append(("overall", [results[n]["overall"] for n in names]))
    for task, per_run in blocks:
        counts = {b["episodes"] for b in per_run}
        episodes = str(per_run[0]["episodes"]) if len(counts) == 1 else "/".join(map(str, counts))
        row = [task, episodes] + [f"{rate(b):.1f}%" for b in per_run]
        if len(names) > 1:
            row.append(f"{rate(per_run[-1]) - rate(per_run[0]):+.1f}%")
        rows.append(row)
    return text_table(header, rows, total=True)


def paired_outcomes(base_dir: str | Path, other_dir: str | Path) -> dict:
    """Episodes of two runs paired by (task, episode index), i.e. by layout seed.

    Returns ``pairs`` (error-free episodes in both runs: a layout that errored in either
    run is left out, see :mod:`vlar_torchrl.evaluation.pairing`), ``fixed`` (failed in the
    base run, succeeded in the other), ``broken`` (the reverse) and the sign test's ``p``:
    the ``overall`` pairing of ``vlar report``.

    Raises:
        ValueError: (:class:`~vlar_torchrl.evaluation.pairing.PairingError`) the runs ran
            other layouts (not the same ``--seed``).
    """
    paired = pair_episodes(
        read_episodes(Path(base_dir) / "eval.mcap"),
        read_episodes(Path(other_dir) / "eval.mcap"),
        str(base_dir),
        str(other_dir),
    )
    return paired["overall"]
