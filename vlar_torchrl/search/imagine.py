"""Closed-loop rollouts of a policy inside a world model, batched over every row.

The horizon search (:mod:`vlar_torchrl.search.horizon`) scores a candidate by what
happens when the frozen base policy acts on from it: each tree edge is H control steps
of the base policy with the candidate's correction added, and each new leaf is continued
for R more steps by the base policy alone. This module runs those rollouts for all the
``[N]`` rows of a batch (all roots times all children) at once: one policy call and one
world-model ``step`` per control step, only for the rows still running.

Imagination needs what the base policy reads. A world model predicts the state, but
nothing of the episode's identity (the layout seed a scripted policy keys its noise by),
so ``context_keys`` are copied from the start states into every imagined state; a model
that does not count steps gets ``step_key`` advanced by one per step.

Examples:
    >>> import torch
    >>> from vlar_torchrl.envs import make_env
    >>> from vlar_torchrl.policies import ScriptedExpert
    >>> from vlar_torchrl.search.imagine import imagine
    >>> from vlar_torchrl.values import OracleRewardValue
    >>> from vlar_torchrl.world_models import SimulatorWorldModel
    >>> env = make_env("reach", render=False, return_sim_state=True)
    >>> model = SimulatorWorldModel(make_env("reach", render=False, return_sim_state=True,
    ...                                      terminate_on_success=True, steps_after_success=0))
    >>> start = env.reset().unsqueeze(0).expand(3).clone()  # 3 rows from the same state
    >>> correction = torch.tensor([[0.0] * 4, [0.5, 0, 0, 0], [-0.5, 0, 0, 0]])
    >>> out = imagine(model, ScriptedExpert("reach"), OracleRewardValue(), start, steps=6,
    ...               correction=correction, correction_steps=3, record_at=3)
    >>> out.score.shape, out.recorded["observation", "state"].shape, out.steps.tolist()
    (torch.Size([3]), torch.Size([3, 39]), [6, 6, 6])
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.model_based import ModelBasedEnvBase

from .base import unravel

__all__ = ["ImaginedRollout", "LEAF_SCORES", "imagine"]

#: How a rollout's values become its score: the best value seen along it, or the last.
LEAF_SCORES = ("max", "last")


@dataclass
class ImaginedRollout:
    """What :func:`imagine` returns for ``N`` rows.

    Attributes:
        score: ``[N]`` the rollout's score (where the model predicted success, 1, or its
            success probability at that step with ``success_probability_key``).
        success: ``[N]`` the model predicted success at some step.
        done: ``[N]`` the rollout ended (success or the model's done) before its last step.
        recorded: ``[N]`` the state after ``record_at`` steps (or at the step the row
            ended, if earlier); ``None`` without ``record_at``.
        recorded_done: ``[N]`` the row had ended by ``record_at`` steps.
        steps: ``[N]`` world-model steps taken by each row.
        disagreement: ``[N]`` the mean over the row's steps of the mean of
            ``disagreement_key`` over its last dim; ``None`` without ``disagreement_key``.
        model_time_s, value_time_s: seconds spent in the world model and in the value.
    """

    score: torch.Tensor
    success: torch.Tensor
    done: torch.Tensor
    recorded: TensorDictBase | None
    recorded_done: torch.Tensor
    steps: torch.Tensor
    model_time_s: float
    value_time_s: float
    disagreement: torch.Tensor | None = None


@torch.no_grad()
def imagine(
    world_model: ModelBasedEnvBase,
    policy: TensorDictModuleBase,
    value: TensorDictModuleBase,
    start: TensorDictBase,
    steps: int,
    *,
    correction: torch.Tensor | None = None,
    correction_steps: int = 0,
    record_at: int | None = None,
    state_keys: list | None = None,
    context_keys: tuple = ("episode_seed",),
    step_key: NestedKey = "step_count",
    action_key: NestedKey = "action",
    value_key: NestedKey = "state_value",
    success_key: NestedKey = "success",
    success_probability_key: NestedKey | None = None,
    disagreement_key: NestedKey | None = None,
    policy_state_keys: tuple = (),
    leaf_score: str = "max",
    low: torch.Tensor | None = None,
    high: torch.Tensor | None = None,
) -> ImaginedRollout:
    """Roll ``policy`` out for ``steps`` steps in ``world_model`` from the ``[N]`` rows of
    ``start``; the first ``correction_steps`` actions get ``correction`` ``[N, A]`` added.

    Each step calls ``policy`` once on the rows still running, adds the correction (while
    ``t < correction_steps``), clips to ``[low, high]``, calls ``world_model.step`` once,
    then ``value`` once on the predicted states. A row stops when the model says done or
    success. Its score is the best (``leaf_score="max"``) or last (``"last"``) value of
    the states it reached, and 1 where success was predicted (or the predicted success
    probability, see ``success_probability_key``).

    Args:
        world_model: a ``ModelBasedEnvBase`` with batch size ``()``.
        policy: writes ``action_key`` from the world model's state (plus the context).
        value: writes ``value_key`` ``[..., 1]`` from the world model's next state.
        start: ``[N]`` start states: the world model's state keys (and the non-tensor
            observations and context the policy reads).
        steps: control steps to imagine (>= 1).
        correction: ``[N, A]`` added to the policy's action during the first
            ``correction_steps`` steps, or None.
        record_at: also return the state after this many steps (0 <= record_at <= steps).
        state_keys: the entries carried from one step to the next where the world model
            predicts them (default: every tensor entry of ``start``).
        context_keys: entries of ``start`` copied into every imagined state.
        step_key: a step counter the policy may read, advanced where the model does not.
        success_probability_key: the world model's success probability: a row that ends
            on predicted success scores it, not 1 (``None``, or not written: 1).
        disagreement_key: the world model's spread of its prediction, averaged along each
            rollout into :attr:`ImaginedRollout.disagreement`; ``None``: not read.
        policy_state_keys: the policy's own entries (LeRobot's action queue, see
            :func:`~vlar_torchrl.search.base.policy_state_keys`), carried from its output
            to the next step where ``start`` holds them (else it restarts every step).
        leaf_score: ``"max"`` or ``"last"``.
        low, high: bounds of the executed action (broadcast to ``[N, A]``).
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if leaf_score not in LEAF_SCORES:
        raise ValueError(f"leaf_score must be one of {LEAF_SCORES}, got {leaf_score!r}")
    if record_at is not None and not 0 <= record_at <= steps:
        raise ValueError(f"record_at must be in [0, {steps}], got {record_at}")
    args = locals()  # the options, as given
    return _rollout(
        world_model, policy, value, start, steps, _Options(**{f: args[f] for f in _Options._fields})
    )


class _Options(NamedTuple):
    """:func:`imagine`'s keyword options."""

    correction: torch.Tensor | None
    correction_steps: int
    record_at: int | None
    state_keys: list | None
    context_keys: tuple
    step_key: NestedKey
    action_key: NestedKey
    value_key: NestedKey
    success_key: NestedKey
    success_probability_key: NestedKey | None
    disagreement_key: NestedKey | None
    policy_state_keys: tuple
    leaf_score: str
    low: torch.Tensor | None
    high: torch.Tensor | None


def _rollout(world_model, policy, value, start, steps: int, o: _Options) -> ImaginedRollout:
    """:func:`imagine`'s rollout, its options checked."""
    n = start.batch_size[0]
    device = start.device if start.device is not None else torch.device("cpu")
    # ``live`` holds the rows still running, compacted: ``rows`` maps them to [0, n)
    # (None while every row runs). Rows leave it only when they end, so indexing happens
    # once per step at which some row ends, not at every step. Its entries are replaced,
    # never written in place, so it shares them with ``start`` without changing it.
    live = start.clone(recurse=False)
    leaves = [key for key, val in live.items(True, True) if isinstance(val, torch.Tensor)]
    names = {unravel(key) for key in leaves}
    context = {unravel(key) for key in o.context_keys} & names
    has_step = unravel(o.step_key) in names
    scores = _Scores(n, device)
    recorded = live.clone() if o.record_at == 0 else None
    recorded_done = torch.zeros(n, dtype=torch.bool, device=device)
    model_time = value_time = 0.0
    rows = None
    finals = None  # [n] the last states of the rows that ended before record_at
    carried = None  # the leaves the world model predicts (context entries stay as given)
    own = {unravel(key) for key in o.policy_state_keys}
    kept = [key for key in leaves if unravel(key) in own]  # the policy's state, as it wrote it
    actions = _Actions(o)
    for t in range(steps):
        sub = policy(live.clone(recurse=False))
        sub.set(o.action_key, actions(sub.get(o.action_key), t, rows))
        t0 = time.perf_counter()
        nxt = world_model.step(sub).get("next")
        t1 = time.perf_counter()
        nxt = value(nxt)
        value_time += time.perf_counter() - t1
        model_time += t1 - t0
        ended = scores.update(
            t, nxt, rows, o.value_key, o.success_key, o.success_probability_key, o.disagreement_key
        )
        # the next state: what the model predicts, the step counter, the context as given
        if carried is None:
            carried = _carried(nxt, leaves, o.state_keys, context)
        step = sub.get(o.step_key) if has_step else None
        for key in carried:
            val = nxt.get(key, None)
            if val is not None:
                live.set(key, val)
        for key in kept:
            live.set(key, sub.get(key))
        if has_step and nxt.get(o.step_key, None) is None:
            live.set(o.step_key, step + 1)
        if o.record_at is not None and t + 1 == o.record_at:
            recorded = _all_rows(live, rows, finals, leaves)
            recorded_done = scores.done.clone()
        if bool(ended.any()):
            if o.record_at is not None and recorded is None:
                finals = _keep_finals(finals, live, rows, ended, leaves)
            keep = (~ended).nonzero().squeeze(1)
            if rows is None:  # from now on the results are written row by row
                scores.per_row()
            if keep.numel() == 0:
                break
            live = live[keep]
            rows = keep if rows is None else rows[keep]
    if o.record_at is not None and recorded is None:
        # every row ended before record_at: its last state is the recorded one
        recorded = finals.clone()
        recorded_done = scores.done.clone()
    return scores.result(o.leaf_score, recorded, recorded_done, model_time, value_time)


class _Actions:
    """The executed action of step ``t``: the policy's, plus the correction while
    ``t < correction_steps``, clipped to ``[low, high]`` (both cast once, at first use)."""

    def __init__(self, o: _Options):
        self.o, self.held, self.bounds = o, None, None

    def __call__(self, action: torch.Tensor, t: int, rows) -> torch.Tensor:
        o = self.o
        if o.correction is not None and t < o.correction_steps:
            if self.held is None:
                self.held = o.correction.to(action.dtype)
            held = self.held if rows is None else self.held[rows]
            action = action + held.reshape(action.shape)
        if o.low is not None:
            if self.bounds is None:
                self.bounds = (o.low.to(action), o.high.to(action))
            action = torch.maximum(torch.minimum(action, self.bounds[1]), self.bounds[0])
        return action


class _Scores:
    """The per-row results of :func:`imagine`'s rollout. While every row runs (``rows``
    None), they are plain references to each step's outputs (``taken`` is a count); they
    become tensors written row-wise at the first step some row ends (:meth:`per_row`)."""

    def __init__(self, n: int, device):
        self.n, self.device = n, device
        self.best = self.last = self.done = self.spread = None
        self.success = torch.zeros(n, dtype=torch.bool, device=device)
        self.sure = torch.ones(n, device=device)  # the success probability at the success step
        self.taken = 0

    def update(self, t, nxt, rows, value_key, success_key, probability_key, disagreement_key):
        """Step ``t``'s values, successes and spread of the running ``rows``; returns which
        of them ended (the model's done, or success)."""
        device = self.device
        v = nxt.get(value_key).reshape(-1).to(device=device, dtype=torch.get_default_dtype())
        ended = nxt.get("done").reshape(-1).to(device=device, dtype=torch.bool)
        hit = nxt.get(success_key, None)
        if hit is not None:
            hit = hit.reshape(-1).to(device=device, dtype=torch.bool)
            ended = ended | hit
            v = v.masked_fill(hit, 1.0)
            p = None if probability_key is None else nxt.get(probability_key, None)
            if p is not None and bool(hit.any()):
                p = p.reshape(-1).to(device=device, dtype=self.sure.dtype)
                if rows is None:
                    self.sure = torch.where(hit, p, self.sure)
                else:
                    self.sure[rows] = torch.where(hit, p, self.sure[rows])
        if disagreement_key is not None:
            d = nxt.get(disagreement_key)
            d = d.reshape(d.shape[0], -1).mean(-1).to(device=device, dtype=v.dtype)
            if rows is None:
                self.spread = self.spread + d if t else d
            else:
                self.spread[rows] += d
        if rows is None:
            self.best = torch.maximum(self.best, v) if t else v
            self.last = v
            if hit is not None:
                self.success |= hit
            self.taken = t + 1
            self.done = ended
        else:
            self.best[rows] = torch.maximum(self.best[rows], v) if t else v
            self.last[rows] = v
            if hit is not None:
                self.success[rows] |= hit
            self.taken[rows] += 1
            self.done[rows] = ended
        return ended

    def per_row(self) -> None:
        self.best, self.last, self.done = self.best.clone(), self.last.clone(), self.done.clone()
        self.spread = self.spread.clone() if self.spread is not None else None
        self.taken = self._taken()

    def _taken(self) -> torch.Tensor:
        if isinstance(self.taken, int):
            return torch.full((self.n,), self.taken, dtype=torch.long, device=self.device)
        return self.taken

    def result(self, leaf_score, recorded, recorded_done, model_time, value_time):
        taken = self._taken()
        score = self.best if leaf_score == "max" else self.last
        score = torch.where(self.success, self.sure.to(score.dtype), score)
        spread = self.spread
        disagreement = spread / taken.to(spread.dtype) if spread is not None else None
        return ImaginedRollout(
            score=score,
            success=self.success,
            done=self.done,
            recorded=recorded,
            recorded_done=recorded_done,
            steps=taken,
            model_time_s=model_time,
            value_time_s=value_time,
            disagreement=disagreement,
        )


def _carried(nxt: TensorDictBase, leaves: list, state_keys, context: set) -> list:
    """The leaves carried from one imagined step to the next: those the world model
    predicts (among ``state_keys`` when given), but the context."""
    predicted = {unravel(key) for key in nxt.keys(True, True)}
    if state_keys is not None:
        predicted &= {unravel(key) for key in state_keys}
    return [key for key in leaves if unravel(key) in predicted and unravel(key) not in context]


def _keep_finals(finals, live: TensorDictBase, rows, ended, leaves: list) -> TensorDictBase:
    """``finals`` with the last states of the rows that just ``ended``."""
    if finals is None:  # the first rows to end: every row is still in live
        return live.clone()
    gone = rows[ended]
    for key in leaves:
        finals.get(key)[gone] = live.get(key)[ended]
    return finals


def _all_rows(live: TensorDictBase, rows, finals, leaves: list) -> TensorDictBase:
    """The ``[n]`` states: the running rows' from ``live``, the ended rows' from ``finals``."""
    if rows is None:
        return live.clone()
    out = finals.clone()
    for key in leaves:
        out.get(key)[rows] = live.get(key)
    return out
