"""The KDE prior module: density (eq. 6), sampling, the Top-k expansion (eq. 2), task index.

Eq. (6): given offline actions ``a_1 .. a_n`` (or flattened chunks of ``H`` actions),
``pi_KDE(a) = 1/n sum_i K_h(a - a_i)`` with a Gaussian kernel ``K_h``. Eq. (2) expands a
node whose action is ``a_i``: draw ``N`` candidates from the prior, keep the ``k`` nearest
to ``a_i`` (Euclidean distance). :class:`KDEPrior` is fitted by :mod:`.fit`'s functions and
saved by :mod:`.saving`; its densities (:meth:`~KDEPrior.log_prob`,
:meth:`~KDEPrior.expansion_log_prob`) are :mod:`.density`'s.

Examples:
    >>> import torch
    >>> from vlar_torchrl.prior import KDEPrior, KDEPriorConfig
    >>> actions = torch.randn(500, 4, generator=torch.Generator().manual_seed(0))
    >>> prior = KDEPrior(actions, KDEPriorConfig(bandwidth="scott"), num_samples=64)
    >>> prior.log_prob(torch.zeros(3, 4)).shape
    torch.Size([3])
    >>> g = torch.Generator().manual_seed(1)
    >>> children, log_prob = prior.expand(torch.zeros(2, 4), 64, 8, generator=g)
    >>> children.shape, log_prob.shape
    (torch.Size([2, 8, 4]), torch.Size([2, 8]))
    >>> bool((children.norm(dim=-1).diff(dim=-1) >= 0).all())  # nearest first
    True
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data.vla import ACTION_KEY, INSTRUCTION_KEY

from .config import KDEPriorConfig
from .density import KDEDensity
from .fit import (
    FittedKDE,
    check_finite,
    check_fitted,
    episode_points,
    fit_kde,
    lerobot_episodes,
    whitening,
)
from .saving import KDEPriorSaving

__all__ = ["CANDIDATES_KEY", "LOG_PROB_KEY", "KDEPrior"]

CANDIDATES_KEY = ("prior", "candidates")
LOG_PROB_KEY = ("prior", "log_prob")


class KDEPrior(KDEPriorSaving, KDEDensity, TensorDictModuleBase):
    """A Gaussian KDE over actions (eq. 6) that expands search nodes by Top-k (eq. 2).

    The density of ``x`` under the KDE of task ``t`` with ``n_t`` points ``a_i`` is
    ``1/n_t sum_i N(x; a_i, S_t)`` where the kernel covariance ``S_t`` is
    ``diag(h_t ** 2)`` (``covariance="diagonal"``) or ``factor**2 * cov(data_t)``
    (``"full"``, as ``scipy.stats.gaussian_kde``); see :class:`KDEPriorConfig`.

    As a module it reads ``anchor_key`` ``[*B, D]`` (or ``[*B, H, A]``, flattened) and, for a
    per-task prior, ``instruction_key`` (strings), and writes ``("prior", "candidates")``
    ``[*B, k, D]``, the ``k = num_children`` nearest of ``num_samples`` draws, and
    ``("prior", "log_prob")`` ``[*B, k]``. The module draws from torch's global generator;
    :meth:`expand` takes a generator or the noise itself.

    The constructor takes either the data, ``points``, and fits it (as :meth:`fit`), or
    the fitted tensors, ``centres``, ``counts``, ``kernel`` and ``tasks`` (as
    :func:`~vlar_torchrl.prior.fit.fit_kde` returns them, and as loading reads them).

    Args:
        points: ``[n, D]`` actions (or flattened chunks), or a dict from instruction to
            ``[n_t, D]`` (one KDE per instruction with ``per_task``, else all pooled). Kept
            in their floating dtype (float64 stays float64); other dtypes become float32.
        config: how to fit (bandwidth, covariance, chunk size, ...); with fitted tensors,
            how they were fitted (``chunk_size`` and ``covariance`` are read).
        centres: ``[T, n_max, D]`` the kernel centres of each KDE (zero-padded rows after
            ``counts[t]``); its floating dtype is the prior's.
        counts: ``[T]`` centres of each KDE.
        kernel: ``[T, D]`` kernel standard deviations (diagonal) or ``[T, D, D]`` lower
            Cholesky factors of the kernel covariance (full).
        tasks: the instruction of each KDE of a per-task prior (``config.per_task``), else
            None (``T = 1``).
        anchor_key: the entry holding the action to expand around.
        instruction_key: the entry holding the instruction (read only when per-task).
        num_samples: ``N``, candidates drawn per expansion by :meth:`forward`.
        num_children: ``k``, candidates kept per expansion by :meth:`forward`.
        device: where the prior lives (default: the points' or centres' device).

    Attributes:
        dim: ``D = chunk_size * action_dim``.
        action_dim: ``A``.
        chunk_size: ``H``.
        tasks: the instructions of a per-task prior, in task-index order, else None.
    """

    pretrained_format = "vlar_torchrl.KDEPrior"
    pretrained_name = "prior"
    pretrained_hint = "write it with KDEPrior.save_pretrained (or `vlar train prior`)"
    config_class = KDEPriorConfig
    weights_file = "prior.safetensors"

    def __init__(
        self,
        points: torch.Tensor | dict[str, torch.Tensor] | None = None,
        config: KDEPriorConfig | None = None,
        *,
        centres: torch.Tensor | None = None,
        counts: torch.Tensor | None = None,
        kernel: torch.Tensor | None = None,
        tasks: Sequence[str] | None = None,
        anchor_key=ACTION_KEY,
        instruction_key=INSTRUCTION_KEY,
        num_samples: int = 256,
        num_children: int = 8,
        device: torch.device | str | None = None,
    ):
        super().__init__()
        config = KDEPriorConfig() if config is None else config
        if points is not None:
            if any(x is not None for x in (centres, counts, kernel, tasks)):
                raise ValueError(
                    "give the data (points) to fit, or the fitted tensors (centres, counts, "
                    "kernel, tasks), not both"
                )
            fitted = fit_kde(points, config)
        else:
            config.validate()
            fitted = FittedKDE(centres, counts, kernel, None if tasks is None else list(tasks))
            check_fitted(config, fitted)
        if num_samples < 1 or num_children < 1 or num_children > num_samples:
            raise ValueError(
                f"need 1 <= num_children <= num_samples, got num_children={num_children}, "
                f"num_samples={num_samples}; the Top-k keeps k of the N candidates"
            )
        points = fitted.centres if device is None else fitted.centres.to(device)
        counts, kernel, tasks = fitted.counts, fitted.kernel, fitted.tasks
        self.config = config
        self.tasks = tasks
        self._task_ids = {s: i for i, s in enumerate(tasks)} if tasks is not None else None
        self.dim = int(points.shape[-1])
        self.chunk_size = int(config.chunk_size)
        self.action_dim = self.dim // self.chunk_size
        self.num_samples = int(num_samples)
        self.num_children = int(num_children)
        self.anchor_key = anchor_key
        self.instruction_key = instruction_key
        self.in_keys = [anchor_key] + ([instruction_key] if tasks is not None else [])
        self.out_keys = [CANDIDATES_KEY, LOG_PROB_KEY]

        device, dtype = points.device, points.dtype
        self.register_buffer("_points", points)
        self.register_buffer("_counts", counts.to(device=device, dtype=torch.long))
        self.register_buffer("_kernel", kernel.to(device=device, dtype=dtype))
        # From the stored (dtype-rounded) kernel, so a reloaded copy agrees bitwise.
        whiten, white, log_norm = whitening(points, self._kernel, counts, config.covariance)
        self.register_buffer("_whiten", whiten.to(device=device, dtype=dtype), persistent=False)
        self.register_buffer("_white", white.to(device=device, dtype=dtype), persistent=False)
        self.register_buffer("_log_norm", log_norm.to(device=device, dtype=dtype), persistent=False)
        # task -> the regions of the expansions' density (config.density_points), built on
        # first use: derived from the stored points, never saved
        self._regions: dict[int, tuple[torch.Tensor, ...]] = {}

    @classmethod
    def fit(
        cls,
        points: torch.Tensor | dict[str, torch.Tensor],
        config: KDEPriorConfig | None = None,
        **kw,
    ) -> KDEPrior:
        """Fit on ``points`` (see the constructor's ``points``); ``**kw``: the
        constructor's keyword arguments (keys, ``num_samples``, ``device``, ...)."""
        config = KDEPriorConfig() if config is None else config
        return cls(config=config, **fit_kde(points, config).as_kwargs(), **kw)

    @classmethod
    def from_episodes(
        cls,
        actions: torch.Tensor,
        episode_index: torch.Tensor,
        config: KDEPriorConfig | None = None,
        *,
        task_index: torch.Tensor | None = None,
        tasks: Sequence[str] | None = None,
        **kw,
    ) -> KDEPrior:
        """Fit on the actions of episodes: windows of ``chunk_size`` never cross episodes.

        The arguments are :func:`~vlar_torchrl.prior.fit.episode_points`'s (``actions``
        ``[n, A]``, ``episode_index`` ``[n]``, with ``per_task`` ``task_index`` ``[n]`` and
        ``tasks``), and the constructor's keyword arguments (``**kw``).
        """
        config = KDEPriorConfig() if config is None else config
        points = episode_points(actions, episode_index, config, task_index=task_index, tasks=tasks)
        return cls.fit(points, config, **kw)

    @classmethod
    def from_lerobot_dataset(
        cls,
        root: str | Path,
        config: KDEPriorConfig | None = None,
        *,
        action_key: str = "action",
        **kw,
    ) -> KDEPrior:
        """Fit on the actions of a local LeRobot (v3) dataset folder, without decoding images.

        Rows are ordered by ``(episode_index, frame_index)``; with ``per_task`` each task of
        ``dataset.meta.tasks`` present in the data gets its own KDE, keyed by its string.

        Args:
            root: the dataset folder (holding ``meta/info.json``).
            config: the fit.
            action_key: the dataset feature holding the actions.
            **kw: the constructor's keyword arguments.
        """
        cols = lerobot_episodes(root, action_key)
        return cls.from_episodes(
            cols["actions"],
            cols["episode_index"],
            config,
            task_index=cols["task_index"],
            tasks=cols["tasks"],
            **kw,
        )

    # ----------------------------------------------------------------- accessors
    @property
    def device(self) -> torch.device:
        return self._points.device

    @property
    def dtype(self) -> torch.dtype:
        return self._points.dtype

    @property
    def density_points(self) -> int | None:
        """Stored points the expansions' density sums over per child (None: all of them);
        see :meth:`expansion_log_prob`."""
        cfg = self.config
        if cfg.density_points is None or self.dim > cfg.density_max_dim:
            return None
        return int(cfg.density_points)

    @property
    def num_points(self) -> list[int]:
        """The number of stored points of each KDE (one entry unless per-task)."""
        return self._counts.tolist()

    def _task_id(self, task: int | str | None) -> int:
        if task is None:
            if self.tasks is not None:
                raise ValueError("a per-task prior needs a task (an index or an instruction)")
            return 0
        if isinstance(task, str):
            return int(self.task_index(task))
        if self.tasks is None:
            raise ValueError("this prior is not per-task; pass task=None")
        if not 0 <= int(task) < len(self.tasks):
            raise ValueError(f"task index {int(task)} is not in [0, {len(self.tasks)})")
        return int(task)

    def centers(self, task: int | str | None = None) -> torch.Tensor:
        """The kernel centres ``[n_t, D]`` (the stored data points) of a task."""
        t = self._task_id(task)
        return self._points[t, : self._counts[t]]

    def kernel_covariance(self, task: int | str | None = None) -> torch.Tensor:
        """The kernel covariance ``[D, D]`` of a task's KDE."""
        kernel = self._kernel[self._task_id(task)]
        return torch.diag(kernel**2) if self.config.covariance == "diagonal" else kernel @ kernel.T

    def task_index(self, instructions) -> torch.LongTensor | None:
        """The task index of each instruction (same nesting as the input); None unless per-task.

        Accepts a string, a (nested) list of strings, or a tensordict ``NonTensorData`` /
        ``NonTensorStack``.
        """
        if self.tasks is None:
            return None
        if hasattr(instructions, "tolist") and not isinstance(instructions, torch.Tensor):
            instructions = instructions.tolist()

        def lookup(x):
            if isinstance(x, str):
                if x not in self._task_ids:
                    known = "\n  ".join(self.tasks)
                    raise ValueError(
                        f"unknown instruction {x!r}; the prior knows {len(self.tasks)}:\n  {known}"
                        "\nfit the prior on data of this task, or use per_task=False"
                    )
                return self._task_ids[x]
            if isinstance(x, (list, tuple)):
                return [lookup(v) for v in x]
            raise TypeError(f"instructions must be strings, got {type(x).__name__}")

        return torch.tensor(lookup(instructions), dtype=torch.long, device=self.device)

    # ------------------------------------------------------------------ inputs
    def _check_x(self, x: torch.Tensor, what: str) -> torch.Tensor:
        x = torch.as_tensor(x, device=self.device)
        if x.ndim == 0 or x.shape[-1] != self.dim:
            raise ValueError(
                f"{what} must be [..., {self.dim}] (chunk_size * action_dim = {self.chunk_size} * "
                f"{self.action_dim}), got shape {tuple(x.shape)}; flatten chunks to H * A"
            )
        check_finite(x, what, "the prior is defined on finite actions only")
        return x.to(self.dtype)

    def _check_task(self, task, batch: torch.Size) -> torch.Tensor:
        if self.tasks is None:
            if task is not None:
                raise ValueError(
                    "this prior is not per-task (one KDE for all data); pass task=None"
                )
            return torch.zeros(batch, dtype=torch.long, device=self.device)
        if task is None:
            raise ValueError(
                f"this prior has one KDE per task ({len(self.tasks)}); pass "
                "task=prior.task_index(instructions)"
            )
        task = torch.as_tensor(task, device=self.device)
        if task.is_floating_point() or task.dtype == torch.bool:
            raise TypeError(f"task must hold integer task indices, got {task.dtype}")
        if task.numel() and (task.min() < 0 or task.max() >= len(self.tasks)):
            raise ValueError(
                f"task indices must lie in [0, {len(self.tasks)}), got {task.unique()}"
            )
        try:
            return torch.broadcast_to(task.long(), batch)
        except RuntimeError:
            raise ValueError(
                f"task of shape {tuple(task.shape)} does not match batch {tuple(batch)}"
            )

    # ----------------------------------------------------------------- sampling
    def sample_with_noise(
        self,
        uniform: torch.Tensor,
        normal: torch.Tensor,
        task: torch.LongTensor | None = None,
    ) -> torch.Tensor:
        """Samples of the KDE as a pure function of the noise.

        Sample ``j`` takes point ``floor(uniform[..., j] * n_t)`` (clamped to ``n_t - 1``) of
        its task and adds ``h * normal[..., j, :]`` (diagonal) or ``L @ normal[..., j, :]``
        (full, ``L`` the kernel's Cholesky factor). Elementwise work only, so each row's
        samples are the same whatever else is in the batch.

        Args:
            uniform: ``[..., N]`` in ``[0, 1]``.
            normal: ``[..., N, D]`` standard normal.
            task: ``[...]`` (broadcast) task indices of a per-task prior, else None.

        Returns:
            ``[..., N, D]``.
        """
        uniform = torch.as_tensor(uniform, device=self.device)
        normal = torch.as_tensor(normal, device=self.device)
        if uniform.ndim == 0 or normal.shape != (*uniform.shape, self.dim):
            raise ValueError(
                f"noise must be uniform [..., N] and normal [..., N, {self.dim}], got "
                f"{tuple(uniform.shape)} and {tuple(normal.shape)}"
            )
        task = self._check_task(task, uniform.shape[:-1])[..., None]  # [..., 1]
        n = self._counts[task]
        index = torch.minimum((uniform.double() * n).floor().long().clamp_min(0), n - 1)
        centres = self._points[task, index]  # [..., N, D]
        kernel = self._kernel[task]  # [..., 1, D] or [..., 1, D, D]
        normal = normal.to(self.dtype)
        if self.config.covariance == "diagonal":
            return centres + kernel * normal
        return centres + (kernel * normal[..., None, :]).sum(-1)

    def _draw_noise(self, batch, n: int, generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Noise for :meth:`sample_with_noise`: first ``uniform``, then ``normal``."""
        opts = dict(generator=generator, device=self.device, dtype=self.dtype)
        uniform = torch.rand(*batch, n, **opts)
        return uniform, torch.randn(*batch, n, self.dim, **opts)

    def sample(
        self,
        shape: tuple[int, ...] | int,
        *,
        generator: torch.Generator | None = None,
        task: torch.LongTensor | None = None,
    ) -> torch.Tensor:
        """Draw from the KDE: ``[*task.shape, *shape, D]`` (``task`` only for a per-task prior).

        Draws the uniform noise, then the normal noise, from ``generator`` (torch's global
        generator when None) and applies :meth:`sample_with_noise`.
        """
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        lead = () if task is None else tuple(torch.as_tensor(task).shape)
        uniform, normal = self._draw_noise(lead, math.prod(shape), generator)
        return self.sample_with_noise(uniform, normal, task).reshape(*lead, *shape, self.dim)

    # ---------------------------------------------------------------- expansion
    def expand(
        self,
        anchor: torch.Tensor,
        num_samples: int,
        num_children: int,
        *,
        task: torch.LongTensor | None = None,
        generator: torch.Generator | None = None,
        noise: tuple[torch.Tensor, torch.Tensor] | None = None,
        include_anchor: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. (2): draw ``N`` candidates per anchor, keep the ``k`` nearest to it.

        Args:
            anchor: ``[M, D]`` (any ``[*B, D]``) the actions of the nodes to expand.
            num_samples: ``N``, candidates drawn per anchor.
            num_children: ``k``, children returned per anchor.
            task: ``[M]`` task indices of a per-task prior, else None.
            generator: source of the noise when ``noise`` is None (uniform, then normal).
            noise: ``(uniform [M, N], normal [M, N, D])`` for :meth:`sample_with_noise`.
            include_anchor: child 0 is the anchor itself, then the ``k - 1`` nearest.

        Returns:
            ``(children [M, k, D], log_prob [M, k])``: children sorted by distance to the
            anchor (after the anchor itself with ``include_anchor``), and their log density
            (:meth:`expansion_log_prob`: over ``density_points`` stored points per child).
        """
        anchor = self._check_x(anchor, "anchor")
        batch = anchor.shape[:-1]
        kept = num_children - 1 if include_anchor else num_children
        if num_children < 1 or kept > num_samples:
            raise ValueError(
                f"num_children={num_children} with num_samples={num_samples}"
                f"{' and include_anchor' if include_anchor else ''}: the Top-k keeps k of the "
                "N candidates, so k must be in [1, N] (N + 1 with include_anchor); raise "
                "num_samples or lower num_children"
            )
        if noise is None:
            uniform, normal = self._draw_noise(batch, num_samples, generator)
        else:
            uniform, normal = noise
            if tuple(uniform.shape) != (*batch, num_samples):
                raise ValueError(
                    f"noise uniform must be [*anchor.shape[:-1], num_samples] = "
                    f"{(*batch, num_samples)}, got {tuple(uniform.shape)}"
                )
        candidates = self.sample_with_noise(uniform, normal, task)  # [*B, N, D]
        # Squared distance orders candidates as the Euclidean distance does.
        dist = (candidates - anchor[..., None, :]).square().sum(-1)
        nearest = torch.topk(dist, kept, dim=-1, largest=False, sorted=True).indices
        children = torch.take_along_dim(candidates, nearest[..., None], dim=-2)
        if include_anchor:
            children = torch.cat([anchor[..., None, :], children], dim=-2)
        child_task = None if task is None else torch.as_tensor(task, device=self.device)[..., None]
        return children, self.expansion_log_prob(children, child_task)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        anchor = tensordict.get(self.anchor_key)
        chunked = (self.chunk_size, self.action_dim)
        if self.chunk_size > 1 and anchor.ndim >= 2 and tuple(anchor.shape[-2:]) == chunked:
            anchor = anchor.flatten(-2)
        task = None
        if self.tasks is not None:
            task = self.task_index(tensordict.get(self.instruction_key))
            task = torch.broadcast_to(task, anchor.shape[:-1])
        children, log_prob = self.expand(anchor, self.num_samples, self.num_children, task=task)
        tensordict.set(CANDIDATES_KEY, children)
        tensordict.set(LOG_PROB_KEY, log_prob)
        return tensordict

    def __repr__(self) -> str:
        tasks = "None" if self.tasks is None else f"{len(self.tasks)}"
        return (
            f"{type(self).__name__}(dim={self.dim} "
            f"(chunk_size={self.chunk_size} x action_dim={self.action_dim}), "
            f"points={self.num_points}, tasks={tasks}, covariance={self.config.covariance!r}, "
            f"bandwidth={self.config.bandwidth!r}, num_samples={self.num_samples}, "
            f"num_children={self.num_children}, in_keys={self.in_keys}, out_keys={self.out_keys})"
        )
