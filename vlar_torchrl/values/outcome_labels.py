"""Outcome labels for the value network: Monte-Carlo discounted returns of success.

The progress label of sec. 3.4 (:mod:`.progress_labels`) is fitted on demonstrations
only, so it says how far along a *successful* episode a state looks, never whether the
episode will succeed. The outcome label is the Monte-Carlo return of a sparse success
reward (Sutton and Barto, *Reinforcement Learning: An Introduction*, 2nd ed., sec. 5.1,
Monte-Carlo prediction of ``v_pi``, here of the base policy ``pi`` that collected it):
an episode earns reward 1 on the step that first reaches success and the episode counts
as over there, so for frame ``t`` of an episode whose first success is at frame ``T_s``

* ``gamma ** (T_s - t)`` for ``t <= T_s``, ``1`` for the frames after ``T_s``;
* ``0`` for every frame of an episode that never succeeds.

"At frame ``T_s``" follows the dataset's columns: ``next.success`` of frame ``t`` is the
outcome of the action taken in frame ``t``'s state, so frame ``T_s`` (the first with
``next.success`` set) is one action from success and gets ``gamma ** 0 = 1``.

Examples:
    >>> import torch
    >>> from vlar_torchrl.values.outcome_labels import outcome_labels
    >>> success = torch.tensor([0, 0, 0, 1, 1, 0, 0, 0], dtype=torch.bool)
    >>> episode = torch.tensor([0, 0, 0, 0, 0, 1, 1, 1])
    >>> outcome_labels(success, episode, gamma=0.5).tolist()
    [0.125, 0.25, 0.5, 1.0, 1.0, 0.0, 0.0, 0.0]
"""

from __future__ import annotations

import math

import torch

__all__ = ["DEFAULT_GAMMA", "episode_outcomes", "outcome_labels", "state_rewards"]

#: The default discount. The base policy's successes on Meta-World take on the order of
#: 50 to 200 control steps, so with 0.99 a state 100 steps before success keeps a label
#: of 0.37 (0.13 at 200 steps): clearly above the failures' 0, yet ranked below a state
#: a few steps from success. A stronger discount (0.9: 0.9 ** 50 = 0.005) would label the
#: early states of successes as failures; 1.0 would not rank by time to success at all.
DEFAULT_GAMMA = 0.99


def _episodes(episode_index: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    episode_index = torch.as_tensor(episode_index).reshape(-1)
    if episode_index.shape[0] != n:
        raise ValueError(f"episode_index has {episode_index.shape[0]} rows but success has {n}")
    episodes, counts = torch.unique_consecutive(episode_index, return_counts=True)
    if episodes.unique().numel() != episodes.numel():
        raise ValueError("the rows of an episode are not contiguous; sort them by episode")
    return episodes, counts


def episode_outcomes(success: torch.Tensor, episode_index: torch.Tensor) -> torch.Tensor:
    """``[n]`` bool: whether each row's episode succeeds at some frame (``next.success``)."""
    success = torch.as_tensor(success).reshape(-1).bool()
    _, counts = _episodes(episode_index, success.numel())
    starts = torch.cumsum(counts, 0) - counts
    won = torch.zeros(counts.numel(), dtype=torch.bool)
    for i, (start, count) in enumerate(zip(starts.tolist(), counts.tolist())):
        won[i] = bool(success[start : start + count].any())
    return won.repeat_interleave(counts)


def outcome_labels(
    success: torch.Tensor, episode_index: torch.Tensor, gamma: float = DEFAULT_GAMMA
) -> torch.Tensor:
    """The outcome label ``[n]`` of every row (see the module docstring).

    Args:
        success: ``[n]`` (or ``[n, 1]``) the dataset's ``next.success`` column.
        episode_index: ``[n]`` the episode of each row; each episode's rows contiguous,
            in time order.
        gamma: the discount, in ``(0, 1]``.
    """
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")
    success = torch.as_tensor(success).reshape(-1).bool()
    _, counts = _episodes(episode_index, success.numel())
    labels = torch.zeros(success.numel(), dtype=torch.float64)
    start = 0
    for count in counts.tolist():
        hits = success[start : start + count].nonzero().reshape(-1)
        if hits.numel():
            t_s = int(hits[0])
            t = torch.arange(count, dtype=torch.float64)
            # frames after T_s: gamma ** negative would exceed 1, the episode is won
            labels[start : start + count] = gamma ** (t_s - t).clamp(min=0)
        start += count
    return labels.float()


def state_rewards(
    reward: torch.Tensor, episode_index: torch.Tensor, reward_scale: float = 10.0
) -> torch.Tensor:
    """``[n]`` the shaped reward of each row's *state*, scaled into ``[0, 1]``: the
    progress term of a success classifier with a progress term (``vlar train value
    --target outcome --reward-weight W``).

    A dataset's ``next.reward`` of frame ``t`` is the reward of the state the action of
    frame ``t`` leads to, that is of frame ``t + 1``'s state; so frame ``t``'s state gets
    ``next.reward`` of frame ``t - 1`` of its episode, and an episode's first frame (whose
    state no recorded step reached) that of its own step. Scaled as the oracle value
    scales it (:class:`~vlar_torchrl.values.OracleRewardValue`): ``clamp(r / reward_scale,
    0, 1)``.

    Examples:
        >>> import torch
        >>> reward = torch.tensor([1.0, 2.0, 4.0, 3.0, 20.0])
        >>> state_rewards(reward, torch.tensor([0, 0, 0, 1, 1]), reward_scale=4.0).tolist()
        [0.25, 0.25, 0.5, 0.75, 0.75]
    """
    if not (reward_scale > 0 and math.isfinite(reward_scale)):
        raise ValueError(f"reward_scale must be a finite number > 0, got {reward_scale}")
    reward = torch.as_tensor(reward).reshape(-1).float()
    _, counts = _episodes(episode_index, reward.numel())
    previous = torch.cat([reward[:1], reward[:-1]])
    first = torch.cumsum(counts, 0) - counts  # each episode's first row: its own reward
    previous[first] = reward[first]
    return (previous / reward_scale).clamp(0.0, 1.0)
