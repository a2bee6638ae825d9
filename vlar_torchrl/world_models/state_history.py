"""The previous states and actions a state world model reads beside the state.

Meta-World's 39 state values hold the current frame and the one before it, which is not
enough to predict the hand: the arm follows a mocap target that each action moves, and
how far the target leads the hand is not in the state. On reach under random held
actions, a linear fit of the hand's next step from its velocity and the action is off by
0.088 cm a step, and 0.020 cm with the two previous actions and frames as well: the
learned model's hand drifts by about the first figure a step over the search's branches
(BENCHMARKS.md, section 1).

A history of ``K`` pairs is ``[s_{t-1}, a_{t-1}, s_{t-2}, a_{t-2}, ...]`` flattened to
``[K * (S + A)]``, the latest first, with the executed (clipped) actions. Before an
episode's first step its pairs are the first state with zero actions (the arm at rest):
what :class:`~vlar_torchrl.envs.MetaWorldEnv` gives with ``state_history=K``, what
:func:`episode_history` rebuilds from a dataset's frames, and what the world model
carries along an imagined branch with :func:`shift_history`.

Examples:
    >>> import torch
    >>> from vlar_torchrl.world_models.state_history import episode_history, shift_history
    >>> state = torch.arange(3.0).reshape(3, 1)            # one episode, S = 1
    >>> action = torch.tensor([[0.5], [2.0], [-0.5]])     # A = 1
    >>> history, complete = episode_history(state, action, torch.zeros(3), torch.arange(3), 2)
    >>> history.tolist(), complete.tolist()
    ([[0.0, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, 0.0], [1.0, 1.0, 0.0, 0.5]], [False, False, True])
    >>> shift_history(history[2:], state[2:], action[2:]).tolist()
    [[2.0, -0.5, 1.0, 1.0]]
"""

from __future__ import annotations

import torch

__all__ = ["HISTORY", "episode_history", "shift_history"]

#: the observation key of the history (:class:`~vlar_torchrl.envs.MetaWorldEnv`'s
#: ``state_history``)
HISTORY = ("observation", "history")


def shift_history(
    history: torch.Tensor, state: torch.Tensor, action: torch.Tensor, low=-1.0, high=1.0
) -> torch.Tensor:
    """The history after executing ``action`` ``[N, A]`` from ``state`` ``[N, S]``: the
    pair ``(state, action clipped to [low, high])`` first, the oldest pair dropped."""
    pair = torch.cat([state, action.clamp(low, high).to(state.dtype)], -1)
    width = pair.shape[-1]
    if history.shape[-1] % width:
        raise ValueError(
            f"a history of {history.shape[-1]} values is not a whole number of "
            f"(state, action) pairs of {width}"
        )
    return torch.cat([pair, history[..., : history.shape[-1] - width]], -1)


def episode_history(
    state: torch.Tensor,
    action: torch.Tensor,
    episode: torch.Tensor,
    frame: torch.Tensor,
    length: int,
    low=-1.0,
    high=1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each frame's history of ``length`` pairs, from dataset columns sorted by (episode,
    frame): ``state`` ``[n, S]``, ``action`` ``[n, A]``, ``episode`` and ``frame`` ``[n]``.

    Returns ``(history [n, length * (S + A)], complete [n])``. A pair before the episode's
    first recorded frame is that frame's state with a zero action (the env's reset);
    ``complete`` is False where one was needed: a dataset episode that starts inside a
    real one (a branch from a restored state) did not start at rest, so a trainer may
    leave those frames out.
    """
    if length < 1:
        raise ValueError(f"a history has length >= 1, got {length}")
    n = state.shape[0]
    index = torch.arange(n)
    episode, frame = episode.reshape(-1), frame.reshape(-1).long()
    first = index - frame  # the episode's first frame, where its frames are contiguous
    bad = (first < 0) | (episode[first.clamp(min=0)] != episode)
    if bool(bad.any()):
        raise ValueError(
            "the dataset's frames are not contiguous from frame 0 in each episode (sorted "
            "by episode, then frame): cannot rebuild the previous states and actions"
        )
    clipped = action.clamp(low, high).to(state.dtype)
    parts = []
    for lag in range(1, length + 1):
        has = frame >= lag
        prev = torch.where(has, index - lag, first)
        parts.append(state[prev])
        parts.append(torch.where(has[:, None], clipped[prev], torch.zeros_like(clipped[prev])))
    return torch.cat(parts, -1), frame >= length
