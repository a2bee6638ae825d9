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

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.model_based import ModelBasedEnvBase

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
        state_keys: the entries carried from one step to the next, where the world model
            predicts them (default: every tensor entry of ``start``); the others keep
            their start values.
        context_keys: entries of ``start`` copied into every imagined state (whatever the
            world model predicts for them).
        step_key: a step counter the policy may read: advanced by one per step where the
            world model does not predict it.
        success_probability_key: where the world model writes its success probability
            (the learned models' ``"success_probability"``): a row that ends on predicted
            success then scores that probability at its success step, not 1, so of two
            branches the model says succeed the surer one ranks higher. ``None``, or a
            world model that does not write it (the simulator): 1.
        disagreement_key: the world model's spread of its prediction (the state
            ensemble's ``("observation", "state_std")``), averaged along each rollout
            into :attr:`ImaginedRollout.disagreement`; ``None``: not read.
        policy_state_keys: the policy's own entries (LeRobot's action queue, see
            :func:`~vlar_torchrl.search.base.policy_state_keys`): those ``start`` holds
            are carried from the policy's output to the next step, so a policy that
            executes chunks open loop does so here as in the env. Where ``start`` holds
            none, the policy restarts at every step (a LeRobot policy then predicts a
            chunk and acts its first action at every step).
        leaf_score: ``"max"`` or ``"last"``.
        low, high: bounds of the executed action (broadcast to ``[N, A]``).
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if leaf_score not in LEAF_SCORES:
        raise ValueError(f"leaf_score must be one of {LEAF_SCORES}, got {leaf_score!r}")
    if record_at is not None and not 0 <= record_at <= steps:
        raise ValueError(f"record_at must be in [0, {steps}], got {record_at}")
    n = start.batch_size[0]
    device = start.device if start.device is not None else torch.device("cpu")
    # ``live`` holds the rows still running, compacted: ``rows`` maps them to [0, n)
    # (None while every row runs). Rows leave it only when they end, so indexing happens
    # once per step at which some row ends, not at every step. Its entries are replaced,
    # never written in place, so it shares them with ``start`` without changing it.
    live = start.clone(recurse=False)
    leaves = [key for key, val in live.items(True, True) if isinstance(val, torch.Tensor)]
    names = {_unravel(key) for key in leaves}
    context = {_unravel(key) for key in context_keys} & names
    has_step = _unravel(step_key) in names
    # While every row runs (``rows`` None), the per-row results are plain references to
    # each step's outputs (``taken`` is a count); they become tensors written row-wise
    # at the first step some row ends.
    best = last = done = spread = None
    success = torch.zeros(n, dtype=torch.bool, device=device)
    sure = torch.ones(n, device=device)  # the success probability at the success step
    taken = 0
    recorded = live.clone() if record_at == 0 else None
    recorded_done = torch.zeros(n, dtype=torch.bool, device=device)
    model_time = value_time = 0.0
    rows = None
    finals = None  # [n] the last states of the rows that ended before record_at
    carried = None  # the leaves the world model predicts (context entries stay as given)
    own = {_unravel(key) for key in policy_state_keys}
    kept = [key for key in leaves if _unravel(key) in own]  # the policy's state, as it wrote it
    bounds = held = None
    for t in range(steps):
        sub = policy(live.clone(recurse=False))
        action = sub.get(action_key)
        if correction is not None and t < correction_steps:
            if held is None:
                held = correction.to(action.dtype)
            action = action + (held if rows is None else held[rows]).reshape(action.shape)
        if low is not None:
            if bounds is None:
                bounds = (low.to(action), high.to(action))
            action = torch.maximum(torch.minimum(action, bounds[1]), bounds[0])
        sub.set(action_key, action)
        t0 = time.perf_counter()
        nxt = world_model.step(sub).get("next")
        t1 = time.perf_counter()
        nxt = value(nxt)
        value_time += time.perf_counter() - t1
        model_time += t1 - t0
        v = nxt.get(value_key).reshape(-1).to(device=device, dtype=torch.get_default_dtype())
        ended = nxt.get("done").reshape(-1).to(device=device, dtype=torch.bool)
        hit = nxt.get(success_key, None)
        if hit is not None:
            hit = hit.reshape(-1).to(device=device, dtype=torch.bool)
            ended = ended | hit
            v = v.masked_fill(hit, 1.0)
            p = None if success_probability_key is None else nxt.get(success_probability_key, None)
            if p is not None and bool(hit.any()):
                p = p.reshape(-1).to(device=device, dtype=sure.dtype)
                if rows is None:
                    sure = torch.where(hit, p, sure)
                else:
                    sure[rows] = torch.where(hit, p, sure[rows])
        if disagreement_key is not None:
            d = nxt.get(disagreement_key)
            d = d.reshape(d.shape[0], -1).mean(-1).to(device=device, dtype=v.dtype)
            if rows is None:
                spread = spread + d if t else d
            else:
                spread[rows] += d
        if rows is None:
            best = torch.maximum(best, v) if t else v
            last = v
            if hit is not None:
                success |= hit
            taken = t + 1
            done = ended
        else:
            best[rows] = torch.maximum(best[rows], v) if t else v
            last[rows] = v
            if hit is not None:
                success[rows] |= hit
            taken[rows] += 1
            done[rows] = ended
        # the next state: what the model predicts, the step counter, the context as given
        if carried is None:
            predicted = {_unravel(key) for key in nxt.keys(True, True)}
            if state_keys is not None:
                predicted &= {_unravel(key) for key in state_keys}
            carried = [
                key for key in leaves if _unravel(key) in predicted and _unravel(key) not in context
            ]
        step = sub.get(step_key) if has_step else None
        for key in carried:
            val = nxt.get(key, None)
            if val is not None:
                live.set(key, val)
        for key in kept:
            live.set(key, sub.get(key))
        if has_step and nxt.get(step_key, None) is None:
            live.set(step_key, step + 1)
        if record_at is not None and t + 1 == record_at:
            recorded = _all_rows(live, rows, finals, leaves)
            recorded_done = done.clone()
        if bool(ended.any()):
            if record_at is not None and recorded is None:
                if finals is None:  # the first rows to end: every row is still in live
                    finals = live.clone()
                else:
                    gone = rows[ended]
                    for key in leaves:
                        finals.get(key)[gone] = live.get(key)[ended]
            keep = (~ended).nonzero().squeeze(1)
            if rows is None:  # from now on the results are written row by row
                best, last, done = best.clone(), last.clone(), done.clone()
                spread = spread.clone() if spread is not None else None
                taken = torch.full((n,), taken, dtype=torch.long, device=device)
            if keep.numel() == 0:
                break
            live = live[keep]
            rows = keep if rows is None else rows[keep]
    if record_at is not None and recorded is None:
        # every row ended before record_at: its last state is the recorded one
        recorded = finals.clone()
        recorded_done = done.clone()
    if isinstance(taken, int):
        taken = torch.full((n,), taken, dtype=torch.long, device=device)
    score = best if leaf_score == "max" else last
    score = torch.where(success, sure.to(score.dtype), score)
    disagreement = spread / taken.to(spread.dtype) if spread is not None else None
    return ImaginedRollout(
        score=score,
        success=success,
        done=done,
        recorded=recorded,
        recorded_done=recorded_done,
        steps=taken,
        model_time_s=model_time,
        value_time_s=value_time,
        disagreement=disagreement,
    )


def _unravel(key) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)


def _all_rows(live: TensorDictBase, rows, finals, leaves: list) -> TensorDictBase:
    """The ``[n]`` states: the running rows' from ``live``, the ended rows' from ``finals``."""
    if rows is None:
        return live.clone()
    out = finals.clone()
    for key in leaves:
        out.get(key)[rows] = live.get(key)
    return out
