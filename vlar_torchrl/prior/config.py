"""How a KDE prior is fitted: :class:`KDEPriorConfig` (bandwidth rule, covariance, chunks).

Examples:
    >>> from vlar_torchrl.prior import KDEPriorConfig
    >>> KDEPriorConfig(bandwidth="0.05").bandwidth_values, KDEPriorConfig().rule
    ([0.05], 'scott')
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = ["KDEPriorConfig"]

_RULES = ("scott", "silverman")
_COVARIANCES = ("diagonal", "full")


@dataclass
class KDEPriorConfig:
    """How a :class:`~vlar_torchrl.prior.KDEPrior` is fitted (eq. 6 of the paper).

    Attributes:
        chunk_size: ``H``. 1 models single actions; ``H > 1`` models windows of ``H``
            consecutive actions of one episode, flattened to ``H * action_dim`` values.
        per_task: one KDE per task (keyed by the instruction string), else one for all data.
        bandwidth: ``"scott"`` or ``"silverman"`` (the rules of ``scipy.stats.gaussian_kde``,
            with ``n`` the number of stored points and ``d`` their dimension), a scalar
            (the kernel's standard deviation, the same in every dimension), or one standard
            deviation per dimension (``H * action_dim`` values, or ``action_dim`` values
            repeated for every step of a chunk). A string holding a number counts as that
            number (command lines pass numbers as strings).
        covariance: ``"diagonal"``: kernel standard deviation ``h_d = factor * std_d`` in
            dimension ``d``. ``"full"``: ``scipy.stats.gaussian_kde``'s kernel covariance
            ``factor**2 * cov(data)``; takes a rule, not a numeric bandwidth.
        max_points: keep at most this many points per KDE, a random subset drawn with
            ``seed`` (for speed on large datasets); the rule's ``n`` is then this number.
        seed: seed of that subset.
        min_bandwidth: floor on a rule's kernel standard deviation in each dimension, so a
            dimension that never changes in the data (a gripper that stays closed over a
            task) keeps a proper density; a numeric ``bandwidth`` is used as given.
        density_points: how many stored points the *expansions'* log density (the log
            prior of eq. 2's Top-k children and of the horizon search's KDE corrections,
            behind the visit-count prior of sec. 3.3) sums over per child, so an expansion
            costs the same whatever the dataset's size: a KDE of more points than this
            evaluates each child on the ``3/4`` of them nearest the child's region (one of
            ``density_points / 2`` regions, centred on seeded stored points) plus a seeded
            sample of ``1/4`` of the others, weighted for all the others. ``None``: every
            point (exact). :meth:`KDEPrior.log_prob` is always exact, and so is a KDE of
            at most this many points. Within tolerance (``bench/planner.py
            --check-density``): on 4-d action priors of 25000 to 30000 points, 4096 points
            give the children's log prior within 0.0013 to 0.014 nats at the 99th
            percentile (0.087 at most) and the same chosen root child in 256 of 256 paper
            preset decisions each; 2048 points do not (0.043 nats, 254 of 256).
        density_max_dim: ``density_points`` applies to priors of at most this many dims
            (``chunk_size * action_dim``); larger ones stay exact. In 16 dims (chunks of 4
            actions) 4096 points are outside the tolerance (0.087 nats at the 99th
            percentile, 5.2 at most): the region of a child holds too few of its nearest
            points.
    """

    chunk_size: int = 1
    per_task: bool = False
    bandwidth: str | float | list[float] = "scott"
    covariance: str = "diagonal"
    max_points: int | None = None
    seed: int = 0
    min_bandwidth: float = 1e-3
    density_points: int | None = 4096
    density_max_dim: int = 4

    def validate(self) -> None:
        if isinstance(self.chunk_size, bool) or int(self.chunk_size) != self.chunk_size:
            raise ValueError(f"chunk_size must be an integer >= 1, got {self.chunk_size!r}")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1 (1 = single actions), got {self.chunk_size}")
        if self.covariance not in _COVARIANCES:
            raise ValueError(
                f"unknown covariance {self.covariance!r}; use 'diagonal' (per-dimension "
                "bandwidth) or 'full' (scipy.stats.gaussian_kde's kernel covariance)"
            )
        rule = self.rule
        if rule is None:
            values = self.bandwidth_values
            if not values:
                raise ValueError("bandwidth is an empty list; give one value per dimension")
            if not all(math.isfinite(v) and v > 0 for v in values):
                raise ValueError(
                    f"bandwidth must be positive and finite (a kernel standard deviation), got "
                    f"{self.bandwidth!r}; pass e.g. 0.05, or a rule: 'scott' or 'silverman'"
                )
            if self.covariance == "full":
                raise ValueError(
                    "covariance='full' scales the data covariance by a rule's factor and takes "
                    f"bandwidth='scott' or 'silverman', got {self.bandwidth!r}; for a numeric "
                    "bandwidth use covariance='diagonal'"
                )
        if self.max_points is not None and self.max_points < 2:
            raise ValueError(f"max_points must be None or >= 2, got {self.max_points}")
        if not (math.isfinite(self.min_bandwidth) and self.min_bandwidth > 0):
            raise ValueError(f"min_bandwidth must be positive and finite, got {self.min_bandwidth}")
        points = self.density_points
        if points is not None and (
            isinstance(points, bool) or not isinstance(points, int) or points < 8
        ):
            raise ValueError(
                f"density_points must be None (exact) or an integer >= 8, got {points!r}"
            )
        dims = self.density_max_dim
        if isinstance(dims, bool) or not isinstance(dims, int) or dims < 1:
            raise ValueError(f"density_max_dim must be an integer >= 1, got {dims!r}")

    @property
    def rule(self) -> str | None:
        """The bandwidth rule, or None when the bandwidth is numeric."""
        bw = self.bandwidth
        if not isinstance(bw, str):
            return None
        try:
            float(bw)
            return None
        except ValueError:
            pass
        if bw.lower() not in _RULES:
            raise ValueError(
                f"unknown bandwidth rule {bw!r}; use 'scott', 'silverman', a number (the kernel "
                "standard deviation) or one number per dimension"
            )
        return bw.lower()

    @property
    def bandwidth_values(self) -> list[float]:
        """A numeric bandwidth as a list (one value, or one per dimension)."""
        bw = self.bandwidth
        if isinstance(bw, (str, int, float)):
            return [float(bw)]
        return [float(v) for v in bw]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
