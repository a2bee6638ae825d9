"""Saving and loading a :class:`~vlar_torchrl.prior.KDEPrior`: ``config.json`` (the fit's
config, the tasks, the keys) and ``prior.safetensors`` (``points`` ``[T, n_max, D]``,
``counts`` ``[T]``, ``kernel``), in :class:`~vlar_torchrl.pretrained.PretrainedMixin`'s
layout; loading builds the prior from these fitted tensors with its constructor.

Examples:
    >>> import tempfile, torch
    >>> from vlar_torchrl.prior import KDEPrior
    >>> prior = KDEPrior(torch.randn(50, 2, generator=torch.Generator().manual_seed(0)))
    >>> folder = tempfile.mkdtemp() + "/prior"
    >>> prior.save_pretrained(folder)
    >>> x = torch.zeros(3, 2)
    >>> torch.equal(KDEPrior.from_pretrained(folder).log_prob(x), prior.log_prob(x))
    True
"""

from __future__ import annotations

import torch
from torchrl.data.vla import ACTION_KEY, INSTRUCTION_KEY

from vlar_torchrl.pretrained import PretrainedMixin, TensorMismatchError

from .config import KDEPriorConfig

__all__ = ["KDEPriorSaving"]

_TENSORS = ("points", "counts", "kernel")


class KDEPriorSaving(PretrainedMixin):
    """The :class:`~vlar_torchrl.pretrained.PretrainedMixin` hooks of ``KDEPrior``."""

    def _pretrained_tensors(self) -> dict[str, torch.Tensor]:
        return {"points": self._points, "counts": self._counts, "kernel": self._kernel}

    def _pretrained_metadata(self) -> dict:
        return {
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

    @classmethod
    def _config_from_metadata(cls, meta: dict) -> KDEPriorConfig:
        config = super()._config_from_metadata(meta)
        tasks = meta.get("tasks")
        if tasks is not None and not (
            isinstance(tasks, list) and all(isinstance(s, str) for s in tasks)
        ):
            raise ValueError(f"tasks must be a list of instructions or null, got {tasks!r}")
        n, k = meta.get("num_samples", 256), meta.get("num_children", 8)
        if not (isinstance(n, int) and isinstance(k, int) and 1 <= k <= n):
            raise ValueError(f"need integers 1 <= num_children <= num_samples, got {k} and {n}")
        return config

    @classmethod
    def _from_saved(cls, config, meta, tensors, device):
        missing = [k for k in _TENSORS if k not in tensors]
        unexpected = sorted(set(tensors) - set(_TENSORS))
        error = TensorMismatchError.of(missing, unexpected)
        if error is not None:
            raise error
        points = tensors["points"]
        if meta.get("dim") is not None and (points.ndim != 3 or points.shape[-1] != meta["dim"]):
            raise TensorMismatchError(
                f"points of shape {tuple(points.shape)}, config.json says dim {meta['dim']}"
            )

        def key(k):
            return tuple(k) if isinstance(k, list) else k

        try:
            return cls(
                config=config,
                centres=points,
                counts=tensors["counts"],
                kernel=tensors["kernel"],
                tasks=meta.get("tasks"),
                anchor_key=key(meta.get("anchor_key", ACTION_KEY)),
                instruction_key=key(meta.get("instruction_key", INSTRUCTION_KEY)),
                num_samples=meta.get("num_samples", 256),
                num_children=meta.get("num_children", 8),
                device=device,
            )
        except ValueError as err:
            raise TensorMismatchError(str(err))
