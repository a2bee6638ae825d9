"""A Gaussian kernel density prior over actions, and the Top-k expansion of the search.

The prior is the paper's eq. (6): given offline actions ``a_1 .. a_n`` (or flattened
chunks of ``H`` consecutive actions), ``pi_KDE(a) = 1/n sum_i K_h(a - a_i)`` with a Gaussian
kernel ``K_h``. The search expands a node whose action is ``a_i`` with eq. (2): draw ``N``
candidates from the prior and keep the ``k`` nearest to ``a_i`` (Euclidean distance).

:class:`KDEPrior` holds the kernel centres and the kernel, evaluates the density
(:meth:`~KDEPrior.log_prob`), samples it (:meth:`~KDEPrior.sample`, or
:meth:`~KDEPrior.sample_with_noise` from noise the caller supplies) and expands anchors
(:meth:`~KDEPrior.expand`, or :meth:`~KDEPrior.forward` on a tensordict).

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

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data.vla import ACTION_KEY, INSTRUCTION_KEY

__all__ = ["KDEPrior", "KDEPriorConfig", "action_windows"]

CANDIDATES_KEY = ("prior", "candidates")
LOG_PROB_KEY = ("prior", "log_prob")
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "prior.safetensors"
_FORMAT = "vlar_torchrl.KDEPrior"
_FORMAT_VERSION = 1
_RULES = ("scott", "silverman")
_COVARIANCES = ("diagonal", "full")
_DIST_CHUNK = 1 << 22  # distance-matrix entries per block in log_prob (16 MiB in float32)


@dataclass
class KDEPriorConfig:
    """How a :class:`KDEPrior` is fitted.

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
    """

    chunk_size: int = 1
    per_task: bool = False
    bandwidth: str | float | list[float] = "scott"
    covariance: str = "diagonal"
    max_points: int | None = None
    seed: int = 0
    min_bandwidth: float = 1e-3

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


def action_windows(
    actions: torch.Tensor, episode_index: torch.Tensor, chunk_size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every window of ``chunk_size`` consecutive actions inside one episode, flattened.

    Args:
        actions: ``[n, A]`` actions, the rows of each episode contiguous and in time order.
        episode_index: ``[n]`` the episode of each row.
        chunk_size: ``H``, the window length.

    Returns:
        ``(windows [m, H * A], start [m])``: window ``j`` is ``actions[start[j] : start[j] + H]``
        flattened time-major; no window crosses an episode boundary.
    """
    if actions.ndim != 2:
        raise ValueError(f"actions must be [n, action_dim], got shape {tuple(actions.shape)}")
    episode_index = torch.as_tensor(episode_index).reshape(-1).to(actions.device)
    if episode_index.shape[0] != actions.shape[0]:
        raise ValueError(
            f"episode_index has {episode_index.shape[0]} rows, actions {actions.shape[0]}"
        )
    if actions.shape[0] == 0:
        raise ValueError("no actions: the dataset is empty")
    episodes, lengths = torch.unique_consecutive(episode_index, return_counts=True)
    if episodes.unique().numel() != episodes.numel():
        raise ValueError(
            "the rows of an episode are not contiguous; sort them by (episode_index, frame_index)"
        )
    short = lengths < chunk_size
    if short.any():
        bad = ", ".join(
            f"episode {e} has {n}"
            for e, n in zip(episodes[short].tolist(), lengths[short].tolist())
        )
        raise ValueError(
            f"chunk_size={chunk_size} is larger than an episode ({bad} actions); lower "
            f"chunk_size to at most {int(lengths.min())} or drop the short episodes"
        )
    if chunk_size == 1:
        return actions, torch.arange(actions.shape[0], device=actions.device)
    n, a = actions.shape
    windows = actions.unfold(0, chunk_size, 1).transpose(1, 2).reshape(-1, chunk_size * a)
    start = torch.arange(n - chunk_size + 1, device=actions.device)
    inside = episode_index[start] == episode_index[start + chunk_size - 1]
    return windows[inside], start[inside]


def _check_finite(x: torch.Tensor, what: str, fix: str) -> None:
    if not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).nonzero()[0].tolist()
        raise ValueError(f"{what} holds NaN or inf (first at index {bad}); {fix}")


def _fit_kernel(points: torch.Tensor, config: KDEPriorConfig, name: str) -> torch.Tensor:
    """The kernel of one KDE, in float64: std ``[D]`` (diagonal) or Cholesky ``[D, D]``."""
    n, d = points.shape
    rule = config.rule
    if rule is None:
        values = torch.tensor(config.bandwidth_values, dtype=torch.float64)
        a = d // config.chunk_size
        if values.numel() == 1:
            values = values.expand(d)
        elif values.numel() == a and config.chunk_size > 1:
            values = values.repeat(config.chunk_size)
        elif values.numel() != d:
            raise ValueError(
                f"bandwidth has {values.numel()} values, the prior's points have {d} dimensions; "
                f"give one value, {d} values" + (f", or {a}" if config.chunk_size > 1 else "")
            )
        return values.clone()
    factor = n ** (-1.0 / (d + 4)) if rule == "scott" else (n * (d + 2) / 4.0) ** (-1.0 / (d + 4))
    floor = config.min_bandwidth
    if config.covariance == "diagonal":
        return (factor * points.std(dim=0, correction=1)).clamp_min(floor)
    cov = torch.atleast_2d(torch.cov(points.T, correction=1)) * factor**2
    cov = cov + torch.diag((floor**2 - cov.diagonal()).clamp_min(0))
    chol, info = torch.linalg.cholesky_ex(cov)
    if info.item() != 0:
        raise ValueError(
            f"the data covariance of {name} is singular (some dimensions are linear combinations "
            "of others), so covariance='full' has no kernel; use covariance='diagonal'"
        )
    return chol


class KDEPrior(TensorDictModuleBase):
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

    Args:
        points: ``[n, D]`` actions (or flattened chunks), or a dict from instruction to
            ``[n_t, D]`` (one KDE per instruction with ``per_task``, else all pooled). Kept
            in their floating dtype (float64 stays float64); other dtypes become float32.
        config: how to fit (bandwidth, covariance, chunk size, ...).
        anchor_key: the entry holding the action to expand around.
        instruction_key: the entry holding the instruction (read only when per-task).
        num_samples: ``N``, candidates drawn per expansion by :meth:`forward`.
        num_children: ``k``, candidates kept per expansion by :meth:`forward`.
        device: where the prior lives (default: the points' device).

    Attributes:
        dim: ``D = chunk_size * action_dim``.
        action_dim: ``A``.
        chunk_size: ``H``.
        tasks: the instructions of a per-task prior, in task-index order, else None.
    """

    def __init__(
        self,
        points: torch.Tensor | dict[str, torch.Tensor],
        config: KDEPriorConfig | None = None,
        *,
        anchor_key=ACTION_KEY,
        instruction_key=INSTRUCTION_KEY,
        num_samples: int = 256,
        num_children: int = 8,
        device: torch.device | str | None = None,
    ):
        super().__init__()
        config = KDEPriorConfig() if config is None else config
        config.validate()
        groups = self._groups(points, config)
        centres, counts, kernels = [], [], []
        subset = torch.Generator().manual_seed(config.seed)
        for name, pts in groups.items():
            if config.max_points is not None and pts.shape[0] > config.max_points:
                keep = torch.randperm(pts.shape[0], generator=subset)[: config.max_points]
                pts = pts[keep.sort().values.to(pts.device)]
            label = f"task {name!r}" if name is not None else "the data"
            kernels.append(_fit_kernel(pts.detach().cpu().double(), config, label))
            centres.append(pts)
            counts.append(pts.shape[0])
        n_max, d = max(counts), centres[0].shape[1]
        padded = centres[0].new_zeros(len(centres), n_max, d)
        for t, pts in enumerate(centres):
            padded[t, : pts.shape[0]] = pts
        self._setup(
            config,
            list(groups) if config.per_task else None,
            padded.to(device) if device is not None else padded,
            torch.tensor(counts),
            torch.stack(kernels),
            anchor_key=anchor_key,
            instruction_key=instruction_key,
            num_samples=num_samples,
            num_children=num_children,
        )

    @staticmethod
    def _groups(points, config: KDEPriorConfig) -> dict:
        if isinstance(points, dict):
            if not points:
                raise ValueError("points is an empty dict: give at least one task's actions")
            groups = {str(k): torch.as_tensor(v) for k, v in points.items()}
            if not config.per_task:
                groups = {None: torch.cat([g.reshape(-1, g.shape[-1]) for g in groups.values()])}
        else:
            if config.per_task:
                raise ValueError(
                    "per_task=True needs points as a dict from instruction to actions; pass a "
                    "dict, or use KDEPrior.from_lerobot_dataset, or set per_task=False"
                )
            groups = {None: torch.as_tensor(points)}
        dims = set()
        for name, pts in groups.items():
            label = f"points of task {name!r}" if name is not None else "points"
            if pts.ndim != 2:
                raise ValueError(f"{label} must be [n, D], got shape {tuple(pts.shape)}")
            if pts.shape[0] == 0 or pts.shape[1] == 0:
                raise ValueError(f"{label} is empty (shape {tuple(pts.shape)}): nothing to fit")
            if pts.shape[0] < 2:
                raise ValueError(
                    f"{label} has {pts.shape[0]} point; a KDE needs at least 2 per task "
                    "(give more data, a smaller chunk_size, or per_task=False)"
                )
            _check_finite(pts, label, "drop or fix those rows before fitting")
            dims.add(pts.shape[1])
        if len(dims) > 1:
            raise ValueError(f"the tasks' points have different widths {sorted(dims)}")
        (d,) = dims
        if d % config.chunk_size:
            raise ValueError(
                f"points have {d} values, not a multiple of chunk_size={config.chunk_size}; "
                "chunked points are H * action_dim wide"
            )
        first = next(iter(groups.values()))
        dtype = first.dtype if first.is_floating_point() else torch.get_default_dtype()
        return {k: v.to(dtype) for k, v in groups.items()}

    def _setup(
        self,
        config,
        tasks,
        points,
        counts,
        kernel,
        *,
        anchor_key,
        instruction_key,
        num_samples,
        num_children,
    ) -> None:
        if num_samples < 1 or num_children < 1 or num_children > num_samples:
            raise ValueError(
                f"need 1 <= num_children <= num_samples, got num_children={num_children}, "
                f"num_samples={num_samples}; the Top-k keeps k of the N candidates"
            )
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
        # Derived from the stored (dtype-rounded) kernel, in float64 on the CPU, so that a
        # fitted prior and its saved-and-reloaded copy agree bitwise.
        k64, d = self._kernel.detach().cpu().double(), self.dim
        if config.covariance == "diagonal":
            whiten = 1.0 / k64  # [T, D]
            white = points.detach().cpu().double() * whiten[:, None, :]
            log_det = k64.log().sum(-1)
        else:
            eye = torch.eye(d, dtype=torch.float64).expand_as(k64)
            whiten = torch.linalg.solve_triangular(k64, eye, upper=False)  # L^-1, [T, D, D]
            white = points.detach().cpu().double() @ whiten.transpose(-1, -2)
            log_det = k64.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        log_norm = -counts.double().log() - 0.5 * d * math.log(2 * math.pi) - log_det
        self.register_buffer("_whiten", whiten.to(device=device, dtype=dtype), persistent=False)
        self.register_buffer("_white", white.to(device=device, dtype=dtype), persistent=False)
        self.register_buffer("_log_norm", log_norm.to(device=device, dtype=dtype), persistent=False)

    @classmethod
    def fit(
        cls,
        points: torch.Tensor | dict[str, torch.Tensor],
        config: KDEPriorConfig | None = None,
        **kw,
    ) -> KDEPrior:
        """Same as the constructor."""
        return cls(points, config, **kw)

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

        Args:
            actions: ``[n, A]``, each episode's rows contiguous and in time order.
            episode_index: ``[n]`` the episode of each row.
            config: the fit; with ``per_task``, ``task_index`` and ``tasks`` are required.
            task_index: ``[n]`` the task of each row, an index into ``tasks``.
            tasks: the instruction string of each task index.
            **kw: the constructor's keyword arguments.
        """
        config = KDEPriorConfig() if config is None else config
        config.validate()
        actions = torch.as_tensor(actions)
        windows, start = action_windows(actions, episode_index, config.chunk_size)
        if not config.per_task:
            return cls(windows, config, **kw)
        if task_index is None or tasks is None:
            raise ValueError("per_task=True needs task_index (per row) and tasks (the strings)")
        task_index = torch.as_tensor(task_index).reshape(-1).to(start.device)[start]
        present = torch.unique(task_index).tolist()
        if present and (present[0] < 0 or present[-1] >= len(tasks)):
            raise ValueError(f"task_index holds {present}, but only {len(tasks)} tasks are named")
        # One group per task present in the data, in task-index order.
        groups = {tasks[t]: windows[task_index == t] for t in present}
        return cls(groups, config, **kw)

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
        from vlar_torchrl.data import read_columns

        try:
            cols = read_columns(root, [action_key])
        except KeyError as err:
            raise KeyError(f"{err.args[0]}; pass action_key=")
        return cls.from_episodes(
            cols[action_key],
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

    # ------------------------------------------------------------------ density
    def _check_x(self, x: torch.Tensor, what: str) -> torch.Tensor:
        x = torch.as_tensor(x, device=self.device)
        if x.ndim == 0 or x.shape[-1] != self.dim:
            raise ValueError(
                f"{what} must be [..., {self.dim}] (chunk_size * action_dim = {self.chunk_size} * "
                f"{self.action_dim}), got shape {tuple(x.shape)}; flatten chunks to H * A"
            )
        _check_finite(x, what, "the prior is defined on finite actions only")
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

    def _log_prob_rows(self, x: torch.Tensor, t: int) -> torch.Tensor:
        """``log pi_KDE(x)`` of eq. (6) for rows ``x [Q, D]`` under task ``t``."""
        n = int(self._counts[t])
        if self.config.covariance == "diagonal":
            wx = x * self._whiten[t]
        else:  # L^-1 x as an explicit sum: no batched matmul, so rows are batch invariant
            wx = (self._whiten[t] * x[:, None, :]).sum(-1)
        centres = self._white[t, :n]
        out = []
        for block in wx.split(max(1, _DIST_CHUNK // n)):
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
            anchor (after the anchor itself with ``include_anchor``), and their log density.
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
        return children, self.log_prob(children, child_task)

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

    # ---------------------------------------------------------------- save/load
    def save_pretrained(self, save_directory: str | Path) -> None:
        """Write ``prior.safetensors`` (points, counts, kernel) and ``config.json``."""
        from safetensors.torch import save_file

        directory = Path(save_directory)
        if directory.exists() and not directory.is_dir():
            raise NotADirectoryError(f"{directory} exists and is not a folder")
        directory.mkdir(parents=True, exist_ok=True)
        tensors = {
            "points": self._points,
            "counts": self._counts,
            "kernel": self._kernel,
        }
        save_file(
            {k: v.detach().cpu().contiguous() for k, v in tensors.items()}, directory / WEIGHTS_NAME
        )
        meta = {
            "format": _FORMAT,
            "format_version": _FORMAT_VERSION,
            "config": self.config.to_dict(),
            "tasks": self.tasks,
            "dim": self.dim,
            "action_dim": self.action_dim,
            "chunk_size": self.chunk_size,
            "num_points": self.num_points,
            "dtype": str(self.dtype).removeprefix("torch."),
            "anchor_key": self.anchor_key,
            "instruction_key": self.instruction_key,
            "num_samples": self.num_samples,
            "num_children": self.num_children,
        }
        (directory / CONFIG_NAME).write_text(json.dumps(meta, indent=2))

    @classmethod
    def from_pretrained(
        cls, pretrained_path: str | Path, *, device: torch.device | str | None = None
    ) -> KDEPrior:
        """Load a prior written by :meth:`save_pretrained` from a local folder."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        directory = Path(pretrained_path)
        hint = "write it with KDEPrior.save_pretrained (or `vlar fit-prior`)"
        if not directory.is_dir():
            raise FileNotFoundError(f"no prior folder at {directory}; {hint}")
        for name in (CONFIG_NAME, WEIGHTS_NAME):
            if not (directory / name).is_file():
                raise FileNotFoundError(f"{directory} has no {name}, so it holds no prior; {hint}")
        try:
            meta = json.loads((directory / CONFIG_NAME).read_text())
            if meta.get("format") != _FORMAT:
                raise ValueError(f"format is {meta.get('format')!r}, expected {_FORMAT!r}")
            if meta.get("format_version") != _FORMAT_VERSION:
                raise ValueError(f"format_version {meta.get('format_version')} is not supported")
            config = KDEPriorConfig(**meta["config"])
            config.validate()
        except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as err:
            raise ValueError(
                f"{directory / CONFIG_NAME} is not a valid prior config ({err}); {hint}"
            )
        try:
            tensors = load_file(directory / WEIGHTS_NAME)
        except (SafetensorError, OSError, ValueError) as err:
            raise ValueError(f"{directory / WEIGHTS_NAME} is corrupt ({err}); {hint}")
        missing = {"points", "counts", "kernel"} - set(tensors)
        points, counts, kernel = (tensors.get(k) for k in ("points", "counts", "kernel"))
        tasks = meta.get("tasks")
        expected_t = len(tasks) if tasks is not None else 1
        if (
            missing
            or points.ndim != 3
            or points.shape[0] != expected_t
            or points.shape[-1] != meta.get("dim")
            or counts.shape != (expected_t,)
            or kernel.shape[:2] != (expected_t, points.shape[-1])
            or counts.max() > points.shape[1]
        ):
            raise ValueError(
                f"{directory / WEIGHTS_NAME} does not match {CONFIG_NAME} (tensors "
                f"{ {k: tuple(v.shape) for k, v in tensors.items()} }, dim {meta.get('dim')}, "
                f"tasks {expected_t}); {hint}"
            )

        def key(k):
            return tuple(k) if isinstance(k, list) else k

        prior = cls.__new__(cls)
        TensorDictModuleBase.__init__(prior)
        prior._setup(
            config,
            tasks,
            points.to(device) if device is not None else points,
            counts,
            kernel,
            anchor_key=key(meta.get("anchor_key", ACTION_KEY)),
            instruction_key=key(meta.get("instruction_key", INSTRUCTION_KEY)),
            num_samples=meta.get("num_samples", 256),
            num_children=meta.get("num_children", 8),
        )
        return prior

    def __repr__(self) -> str:
        tasks = "None" if self.tasks is None else f"{len(self.tasks)}"
        return (
            f"{type(self).__name__}(dim={self.dim} "
            f"(chunk_size={self.chunk_size} x action_dim={self.action_dim}), "
            f"points={self.num_points}, tasks={tasks}, covariance={self.config.covariance!r}, "
            f"bandwidth={self.config.bandwidth!r}, num_samples={self.num_samples}, "
            f"num_children={self.num_children}, in_keys={self.in_keys}, out_keys={self.out_keys})"
        )
