"""The densities of a :class:`~vlar_torchrl.prior.KDEPrior`: eq. (6) exactly, and the
expansions' density over a bounded number of stored points per row.

:class:`KDEDensity` is the part of :class:`~vlar_torchrl.prior.KDEPrior` that evaluates
``log pi_KDE``: :meth:`~KDEDensity.log_prob` sums over every stored point of a task's KDE
(in blocks of :data:`DIST_CHUNK` distances, in whitened coordinates), and
:meth:`~KDEDensity.expansion_log_prob`, what the search's expansions use, may sum over the
``density_points`` stored points of the region nearest each row instead
(:class:`~vlar_torchrl.prior.KDEPriorConfig`). It reads the prior's buffers (``_white``,
``_whiten``, ``_log_norm``, ``_counts``) and input checks; it holds no state of its own
but the regions' cache.

Examples:
    >>> import torch
    >>> from vlar_torchrl.prior import KDEPrior
    >>> prior = KDEPrior(torch.randn(300, 2, generator=torch.Generator().manual_seed(0)))
    >>> x = torch.zeros(4, 2)
    >>> prior.log_prob(x).shape
    torch.Size([4])
    >>> torch.equal(prior.expansion_log_prob(x), prior.log_prob(x))  # few points: exact
    True
"""

from __future__ import annotations

import math

import torch

__all__ = ["DIST_CHUNK", "KDEDensity"]

#: distance-matrix entries per block in log_prob (16 MiB in float32)
DIST_CHUNK = 1 << 22


class KDEDensity:
    """The density methods of :class:`~vlar_torchrl.prior.KDEPrior` (a mixin)."""

    def _whitened(self, x: torch.Tensor, t: int) -> torch.Tensor:
        """``x [..., D]`` in task ``t``'s whitened coordinates (the kernel becomes N(0, I))."""
        if self.config.covariance == "diagonal":
            return x * self._whiten[t]
        # L^-1 x as an explicit sum: no batched matmul, so rows are batch invariant
        return (self._whiten[t] * x[..., None, :]).sum(-1)

    def _log_prob_rows(self, x: torch.Tensor, t: int) -> torch.Tensor:
        """``log pi_KDE(x)`` of eq. (6) for rows ``x [Q, D]`` under task ``t``."""
        n = int(self._counts[t])
        wx = self._whitened(x, t)
        centres = self._white[t, :n]
        out = []
        for block in wx.split(max(1, DIST_CHUNK // n)):
            # Pairwise distances without the |x|^2 + |y|^2 - 2xy expansion: exact to rounding
            # and independent of how many rows are evaluated together.
            dist = torch.cdist(block, centres, compute_mode="donot_use_mm_for_euclid_dist")
            # In place unless autograd needs the distances (cdist's backward reads them).
            dist = dist.square().mul(-0.5) if dist.requires_grad else dist.square_().mul_(-0.5)
            out.append(torch.logsumexp(dist, dim=-1))
        return torch.cat(out) + self._log_norm[t]

    def log_prob(self, x: torch.Tensor, task: torch.LongTensor | None = None) -> torch.Tensor:
        """Log density of eq. (6) at ``x [..., D]``; ``task [...]`` picks each row's KDE."""
        x = self._check_x(x, "x")
        batch = x.shape[:-1]
        task = self._check_task(task, batch).reshape(-1)
        flat = x.reshape(-1, self.dim)
        if self.tasks is None:
            return self._log_prob_rows(flat, 0).reshape(batch)
        out = flat.new_empty(flat.shape[0])
        for t in torch.unique(task).tolist():  # each task has its own points: one pass per task
            rows = task == t
            out[rows] = self._log_prob_rows(flat[rows], t)
        return out.reshape(batch)

    def expansion_log_prob(
        self, x: torch.Tensor, task: torch.LongTensor | None = None
    ) -> torch.Tensor:
        """The log density at ``x [..., D]`` (``task [...]`` picks each row's KDE) that
        expansions use: the log prior of eq. (2)'s Top-k children and of the horizon
        search's KDE corrections, behind the visit-count prior of sec. 3.3.

        :meth:`log_prob` exactly, unless ``config.density_points`` is set, the prior has
        at most ``config.density_max_dim`` dims and a task's KDE holds more points than
        ``density_points``: then each row is evaluated on the ``density_points`` stored
        points of the region nearest it (see :class:`~vlar_torchrl.prior.KDEPriorConfig`),
        so its cost does not grow with the dataset. Each row depends on its own value
        only (batch invariant).
        """
        limit = self.density_points
        counts = self._counts.tolist()
        if limit is None or max(counts) <= limit:
            return self.log_prob(x, task)
        x = self._check_x(x, "x")
        batch = x.shape[:-1]
        task = self._check_task(task, batch).reshape(-1)
        flat = x.reshape(-1, self.dim)
        if self.tasks is None:  # one KDE, of more than density_points points
            return self._region_log_prob(flat, 0).reshape(batch)
        out = flat.new_empty(flat.shape[0])
        for t in torch.unique(task).tolist():
            rows = task == t
            if counts[t] <= limit:
                out[rows] = self._log_prob_rows(flat[rows], t)
            else:
                out[rows] = self._region_log_prob(flat[rows], t)
        return out.reshape(batch)

    def _region_log_prob(self, x: torch.Tensor, t: int) -> torch.Tensor:
        """The expansions' density of rows ``x [Q, D]`` under task ``t``: each row on the
        ``density_points`` weighted points of its region (see :meth:`_region_index`)."""
        centres, index, log_weight = self._region_index(t)
        white = self._white[t, : int(self._counts[t])]
        mode = "donot_use_mm_for_euclid_dist"
        out = []
        # blocks of rows whose gathered points stay within DIST_CHUNK values
        rows = max(1, DIST_CHUNK // (index.shape[1] * (self.dim + 1)))
        for block in self._whitened(x, t).split(rows):
            region = torch.cdist(block, centres, compute_mode=mode).argmin(-1)  # [Q]
            # a row gather (what white[index[region]] gives, copied faster)
            near = torch.nn.functional.embedding(index[region], white)  # [Q, M, D]
            dist = torch.cdist(block[:, None, :], near, compute_mode=mode)[:, 0]  # [Q, M]
            if dist.requires_grad:
                terms = dist.square().mul(-0.5) + log_weight[region]
            else:
                terms = dist.square_().mul_(-0.5).add_(log_weight[region])
            out.append(torch.logsumexp(terms, dim=-1))
        return torch.cat(out) + self._log_norm[t]

    def _region_index(self, t: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(centres [C, D], index [C, M], log_weight [C, M])`` of task ``t``'s regions.

        ``C = M / 2`` region centres are seeded stored points (whitened). Region ``c``
        keeps the ``3/4 M`` stored points nearest its centre (weight 1) and the points of
        one seeded sample of ``M / 4`` that are not among them, each weighted for all the
        points it is not near (``(n - 3/4 M) / count``): the sum over the near points is
        exact, the sample's an unbiased estimate of the rest.
        """
        cached = self._regions.get(t)
        if cached is not None and cached[0].device == self.device:
            return cached
        limit = int(self.density_points)
        n = int(self._counts[t])
        n_near = limit - limit // 4
        n_far = limit - n_near
        white = self._white[t, :n]
        g = torch.Generator().manual_seed(int(self.config.seed) * 1_000_003 + t)
        centres = white[torch.randperm(n, generator=g)[: max(1, limit // 2)].to(self.device)]
        sample = torch.randperm(n, generator=g)[:n_far].to(self.device)
        index, log_weight = [], []
        for block in centres.split(64):
            dist = torch.cdist(block, white, compute_mode="donot_use_mm_for_euclid_dist")
            near = dist.topk(n_near, dim=-1, largest=False, sorted=False).indices
            is_near = torch.zeros_like(dist, dtype=torch.bool).scatter_(1, near, True)
            covered = is_near[:, sample]  # sample points already among the near ones
            count = (~covered).sum(-1, keepdim=True).clamp(min=1).double()
            far = torch.where(covered, -math.inf, torch.log((n - n_near) / count).to(self.dtype))
            index.append(torch.cat([near, sample.expand(len(block), -1)], -1))
            log_weight.append(torch.cat([torch.zeros_like(dist[:, :n_near]), far], -1))
        cached = (centres, torch.cat(index), torch.cat(log_weight))
        self._regions[t] = cached
        return cached
