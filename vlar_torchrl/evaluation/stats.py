"""Success rates with confidence intervals, and rank correlations of batched rankings.

Examples:
    >>> lo, hi = wilson_interval(18, 20)
    >>> round(lo, 3), round(hi, 3)
    (0.699, 0.972)
    >>> import torch
    >>> rank_correlation(torch.tensor([[1.0, 2.0, 3.0], [1.0, 1.0, 1.0]]),
    ...                  torch.tensor([[10.0, 30.0, 20.0], [1.0, 2.0, 3.0]])).tolist()
    [0.5, nan]
"""

from __future__ import annotations

import math

import torch

__all__ = ["rank_correlation", "wilson_interval"]


def rank_correlation(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Spearman's correlation of ``a`` and ``b`` along their last dim, one per row, ties
    at their average rank (rows where either side has no spread give NaN)."""

    def ranks(x):
        x = x.double()
        less = (x.unsqueeze(-1) > x.unsqueeze(-2)).sum(-1).double()
        equal = (x.unsqueeze(-1) == x.unsqueeze(-2)).sum(-1).double()
        return less + (equal - 1) / 2

    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(-1, keepdim=True), rb - rb.mean(-1, keepdim=True)
    return (ra * rb).sum(-1) / ((ra * ra).sum(-1) * (rb * rb).sum(-1)).sqrt()


def wilson_interval(
    successes: int, trials: int, z: float = 1.959963984540054
) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for the default ``z``).

    Unlike the normal approximation it stays inside [0, 1] and is informative at 0% and
    100% success, which evaluation runs hit often.
    """
    if trials <= 0:
        return (0.0, 1.0)
    if not 0 <= successes <= trials:
        raise ValueError(f"successes={successes} must lie in [0, trials={trials}]")
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return (lo, hi)
