"""World models measured where the search uses them: k-step open-loop error from real
states, next to copying the last state, and whether the ensemble's disagreement knows.

The search starts a world model at the base policy's own (often failing) states and
rolls it ``H`` (an edge) to ``H + R`` (edge and continuation) steps ahead. A one-step
error on demonstrations says little about that. :func:`kstep_errors` starts the model at
every real state of a set of recorded trajectories (the base's rollouts), feeds it the
actions that were really taken, and compares its state ``k`` steps later with the real
one, for each ``k`` asked, batched over all starts (one world-model call per step).

For each ``k`` it reports the mean squared error over the starts and state dims
(``mse``), the same for predicting no change (``copy_last_mse``: the state at the start;
a model worth its cost beats it), and, where the model writes a per-dim spread of its
prediction (the state ensemble's ``("observation", "state_std")``), the mean spread and
the Spearman correlation between spread and error over the starts (``calibration``: a
disagreement that ranks the starts by their error the way it should is near 1). Where
the trajectories hold the real ``"success"`` after each step and the model predicts one,
it also reports whether the model's imagined outcome matches the real one: from each
start, did the episode reach success within ``k`` steps, and did the model say so
(``success``: the share of starts that really did, that the model said did, the model's
recall and precision, and their agreement). That is what the horizon search reads from
a world model when its value is predicted success.

Examples:
    >>> import torch
    >>> from vlar_torchrl.world_models.kstep import kstep_errors, spearman
    >>> round(spearman(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([10.0, 30.0, 20.0])), 6)
    0.5
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.envs.model_based import ModelBasedEnvBase
from tqdm.auto import tqdm

__all__ = ["kstep_errors", "spearman"]

STATE = ("observation", "state")
STATE_STD = ("observation", "state_std")


def _ranks(x: torch.Tensor) -> torch.Tensor:
    """Ranks of ``x`` from 0, ties given the mean of their ranks (as Spearman's rho
    defines them), in one pass over the sorted distinct values."""
    _, inverse, counts = torch.unique(x, return_inverse=True, return_counts=True)
    first = torch.cumsum(counts, 0) - counts  # the rank of each value's first copy
    mean_rank = first.double() + (counts.double() - 1) / 2
    return mean_rank[inverse]


def spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    """Spearman's rank correlation of two 1-D tensors (``nan`` if either is constant)."""
    ra, rb = _ranks(a.flatten().double()), _ranks(b.flatten().double())
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denominator = float(ra.norm() * rb.norm())
    return float((ra * rb).sum()) / denominator if denominator > 0 else float("nan")


def _agreement(real: torch.Tensor, predicted: torch.Tensor) -> dict:
    """Shares of ``real`` and ``predicted`` successes, recall, precision and agreement."""
    both = float((real & predicted).sum())
    return {
        "real": float(real.float().mean()),
        "predicted": float(predicted.float().mean()),
        "recall": both / float(real.sum()) if bool(real.any()) else None,
        "precision": both / float(predicted.sum()) if bool(predicted.any()) else None,
        "agreement": float((real == predicted).float().mean()),
    }


@torch.no_grad()
def kstep_errors(
    world_model: ModelBasedEnvBase,
    trajectories: TensorDictBase,
    ks: Sequence[int],
    *,
    lengths: torch.Tensor | None = None,
    state_key: NestedKey = STATE,
    std_key: NestedKey = STATE_STD,
    success_key: NestedKey = "success",
    reset_keys: Sequence[NestedKey] | None = None,
    dims: Sequence[int] | None = None,
    max_starts: int | None = None,
    seed: int = 0,
    progress: bool = False,
) -> dict[int, dict]:
    """The open-loop error of ``world_model`` ``k`` steps after each real state.

    Args:
        world_model: a world model (batch size ``()``, so it steps ``[B]`` at once).
        trajectories: ``[N, T]`` recorded steps with ``state_key`` (the state at each
            step), ``"action"`` (the action taken there) and the ``reset_keys``.
        ks: the horizons, e.g. ``(1, H, H + R)``.
        lengths: ``[N]`` steps of each trajectory that are real (the rest is padding);
            ``None``: all ``T``.
        state_key: the state compared (and given to ``reset`` with the ``reset_keys``).
        std_key: the model's per-dim spread of its prediction, if it writes one.
        success_key: the real success after each step in ``trajectories`` (``[N, T]`` or
            ``[N, T, 1]``) and the model's predicted one; compared where both exist.
        reset_keys: what ``reset`` reads at a start (default: ``state_key`` only).
        dims: the state dims compared (``None``: all).
        max_starts: at most this many starts, drawn with ``seed`` (``None``: all).
        progress: a progress bar over the steps.

    Returns:
        ``{k: {"mse", "copy_last_mse", "ratio", "starts", "spread", "calibration",
        "success"}}`` (``spread`` and ``calibration`` are ``None`` without ``std_key``;
        ``success`` is ``None`` without a real or a predicted success, else ``{"real",
        "predicted", "recall", "precision", "agreement"}``, recall and precision ``None``
        where nothing really, or nothing predicted, reached success).
    """
    ks = _checked(ks, trajectories, state_key)
    n, t = trajectories.batch_size
    lengths = torch.full((n,), t) if lengths is None else torch.as_tensor(lengths).long()
    horizon = ks[-1]
    episode, step = _starts(lengths, horizon, max_starts, seed)
    states = trajectories.get(state_key).double()
    select = slice(None) if dims is None else list(dims)
    keys = list(reset_keys or [state_key])
    roots = trajectories[episode, step].select(*keys).clone()
    td = world_model.reset(roots)
    real_success = None
    if success_key in trajectories.keys(True):
        real_success = trajectories.get(success_key).reshape(n, t).bool()
    real_hit = torch.zeros(len(episode), dtype=torch.bool)
    predicted_hit = torch.zeros(len(episode), dtype=torch.bool)
    out = {}
    for j in tqdm(range(1, horizon + 1), desc="k-step", disable=not progress):
        td.set("action", trajectories.get("action")[episode, step + j - 1])
        td = world_model.step(td)["next"]
        predicts = success_key in td.keys(True)
        if real_success is not None and predicts:
            real_hit |= real_success[episode, step + j - 1]
            predicted_hit |= td.get(success_key).reshape(-1).bool().cpu()
        if j not in ks:
            continue
        real = states[episode, step + j][:, select]
        last = states[episode, step][:, select]
        row = _row(td, real, last, select, state_key, std_key)
        row["success"] = (
            _agreement(real_hit, predicted_hit) if real_success is not None and predicts else None
        )
        out[j] = row
    return out


def _checked(ks, trajectories: TensorDictBase, state_key) -> list[int]:
    """The horizons, sorted; a clear error for bad ones or trajectories that miss a key."""
    ks = sorted({int(k) for k in ks})
    if not ks or ks[0] < 1:
        raise ValueError(f"ks must be positive step counts, got {list(ks)}")
    if trajectories.batch_dims != 2:
        raise ValueError(
            f"trajectories must be [N, T] (episodes, steps), got batch size "
            f"{tuple(trajectories.batch_size)}"
        )
    for key in (state_key, "action"):
        if key not in trajectories.keys(True):
            raise KeyError(f"trajectories have no {key!r}: pass the recorded rollouts' steps")
    return ks


def _starts(lengths: torch.Tensor, horizon: int, max_starts: int | None, seed: int):
    """``(episode, step)`` ``[S]`` of every start with ``horizon`` real steps after it (at
    most ``max_starts`` of them, drawn with ``seed``)."""
    starts = [(i, s) for i in range(len(lengths)) for s in range(int(lengths[i]) - horizon)]
    if not starts:
        raise ValueError(
            f"no start has {horizon} recorded steps after it: the trajectories are too short "
            f"(longest {int(lengths.max())} steps) for k = {horizon}"
        )
    if max_starts is not None and len(starts) > max_starts:
        pick = torch.randperm(len(starts), generator=torch.Generator().manual_seed(seed))
        starts = [starts[j] for j in sorted(pick[:max_starts].tolist())]
    return torch.tensor([i for i, _ in starts]), torch.tensor([s for _, s in starts])


def _row(td, real, last, select, state_key, std_key) -> dict:
    """One horizon's errors: the model's prediction ``td`` against the ``real`` states and
    against copying the ``last`` real one, and the spread's calibration when written."""
    predicted = td.get(state_key).double()[:, select]
    error = ((predicted - real) ** 2).mean(-1)
    copy = ((last - real) ** 2).mean(-1)
    row = {
        "mse": float(error.mean()),
        "copy_last_mse": float(copy.mean()),
        "starts": len(real),
        "spread": None,
        "calibration": None,
    }
    row["ratio"] = row["mse"] / row["copy_last_mse"] if row["copy_last_mse"] > 0 else None
    if std_key in td.keys(True):
        spread = td.get(std_key).double()[:, select].mean(-1)
        row["spread"] = float(spread.mean())
        row["calibration"] = spearman(spread, error)
    return row
