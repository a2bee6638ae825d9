"""Run whole episodes of chosen layouts through TorchRL rollouts on a batched env.

The env is any benchmark's (see :mod:`vlar_torchrl.benchmarks`): its reset reads
``"episode_seed"`` (the layout) and its observations carry ``("next", "done")``.

Examples:
    >>> from vlar_torchrl.envs import make_batched_env
    >>> from vlar_torchrl.policies import ScriptedExpert
    >>> env = make_batched_env("reach", 2, render=False)
    >>> episodes = run_episodes(env, ScriptedExpert("reach"), [0, 1], max_steps=500)
    >>> [int(ep["episode_seed"][0]) for ep in episodes]
    [0, 1]
    >>> bool(episodes[0]["next", "success"].any())
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

__all__ = ["run_episodes", "episode_length"]


def episode_length(trajectory: TensorDictBase) -> int:
    """Steps until the first ``("next", "done")``; the whole length if it never ends."""
    done = trajectory.get(("next", "done")).reshape(trajectory.shape[0], -1).any(-1)
    hits = done.nonzero()
    return int(hits[0]) + 1 if len(hits) else trajectory.shape[0]


@torch.no_grad()
def run_episodes(
    env: EnvBase, policy, episode_seeds: list[int], max_steps: int
) -> list[TensorDictBase]:
    """One episode per seed, all started together on ``env`` (batch size ``[len(seeds)]``).

    Uses ``env.rollout(..., break_when_all_done=True)``: an env that finishes is no longer
    stepped (TorchRL's partial steps) while the others go on. Returns one trajectory per
    seed, cut at its end.
    """
    n = len(episode_seeds)
    if tuple(env.batch_size) != (n,):
        raise ValueError(f"env has batch size {tuple(env.batch_size)}, expected ({n},)")
    seeds = torch.tensor(episode_seeds, dtype=torch.int64).reshape(n, 1)
    start = env.reset(TensorDict({"episode_seed": seeds}, batch_size=[n]))
    rollout = env.rollout(
        max_steps,
        policy,
        tensordict=start,
        auto_reset=False,
        break_when_any_done=False,
        break_when_all_done=True,
    )
    return [rollout[i, : episode_length(rollout[i])] for i in range(n)]
