"""Paired outcomes of two evaluation runs: episodes fixed and broken, and the sign test.

Two runs of the same tasks with the same ``--seed`` run the same layout in episode ``e``
of a task (layout seed ``seed + e``), so their episodes pair by (task, episode index).
An episode *fixed* by the other run failed in the base run and succeeded in the other;
*broken* is the reverse; :func:`sign_test_p` says how likely a split at least that
uneven is if neither run is better.

The rule for errored episodes (an episode whose job failed twice, logged with ``error``
set, see :mod:`vlar_torchrl.evaluation.backends`): a crash says nothing about the policy,
so **a layout that errored in either run is left out of the pair**, in both runs, and
counted in ``errors_left_out``. ``vlar report`` (``report.md``) and
:func:`~vlar_torchrl.evaluation.compare.paired_outcomes` (``comparison.txt`` of the main
job) both pair with :func:`pair_episodes`, so they always give the same counts.

Examples:
    >>> def ep(task, index, success, error=None):
    ...     return {"task": task, "episode_index": index, "episode_seed": index,
    ...             "success": success, "error": error}
    >>> base = [ep("reach-v3", 0, False), ep("reach-v3", 1, True), ep("reach-v3", 2, False)]
    >>> other = [ep("reach-v3", 0, True), ep("reach-v3", 1, True),
    ...          ep("reach-v3", 2, False, error="worker process died")]
    >>> paired = pair_episodes(base, other)
    >>> paired["overall"], paired["errors_left_out"]
    ({'pairs': 2, 'fixed': 1, 'broken': 0, 'p': 1.0}, 1)
    >>> round(sign_test_p(11, 1), 4)
    0.0063
"""

from __future__ import annotations

import math
from collections.abc import Iterable

__all__ = ["PairingError", "count_changes", "episode_key", "pair_episodes", "sign_test_p"]


class PairingError(ValueError):
    """The two runs cannot be paired: the same episode ran different layouts."""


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


def episode_key(episode: dict) -> tuple[str, int]:
    """What pairs an episode summary with its twin in another run: (task, episode index)."""
    return (episode["task"], episode["episode_index"])


def count_changes(base: dict, other: dict, keys: Iterable) -> dict:
    """``pairs``, ``fixed``, ``broken`` and the sign test's ``p`` over the paired episodes
    ``keys`` of ``base`` and ``other`` (episode summaries by :func:`episode_key`)."""
    keys = list(keys)
    fixed = sum(1 for k in keys if other[k]["success"] and not base[k]["success"])
    broken = sum(1 for k in keys if base[k]["success"] and not other[k]["success"])
    return {"pairs": len(keys), "fixed": fixed, "broken": broken, "p": sign_test_p(fixed, broken)}


def pair_episodes(
    base_episodes: Iterable[dict],
    other_episodes: Iterable[dict],
    base_label: str = "the base run",
    other_label: str = "the other run",
) -> dict:
    """Outcomes of the other run against the base run, per task and overall.

    Episodes pair by :func:`episode_key`; a layout that errored in either run is left out
    (see the module's docstring).

    Returns:
        ``tasks`` (task -> :func:`count_changes`, tasks in sorted order, only those with
        a pair), ``overall`` (:func:`count_changes` of all pairs; ``pairs`` is 0 when the
        runs share no error-free episode) and ``errors_left_out`` (episodes of both runs
        left out because one of the two errored).

    Raises:
        PairingError: an episode ran another layout seed in one run than in the other
            (the runs were not started with the same ``--seed``); the labels name them.
    """
    a = {episode_key(e): e for e in base_episodes}
    b = {episode_key(e): e for e in other_episodes}
    shared = sorted(set(a) & set(b))
    for key in shared:
        if a[key]["episode_seed"] != b[key]["episode_seed"]:
            raise PairingError(
                f"episode {key[0]}/{key[1]} ran layout seed {a[key]['episode_seed']} in "
                f"{base_label} but {b[key]['episode_seed']} in {other_label}: run both with "
                "the same --seed to pair them"
            )
    common = [k for k in shared if not a[k].get("error") and not b[k].get("error")]
    tasks = list(dict.fromkeys(k[0] for k in common))
    return {
        "tasks": {t: count_changes(a, b, [k for k in common if k[0] == t]) for t in tasks},
        "overall": count_changes(a, b, common),
        "errors_left_out": len(shared) - len(common),
    }
