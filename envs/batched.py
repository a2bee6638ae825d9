"""Batches of Meta-World environments through TorchRL's ``SerialEnv`` / ``ParallelEnv``.

Examples:
    >>> from vlar_torchrl.envs import make_batched_env
    >>> env = make_batched_env("reach", num_envs=2, render=False)
    >>> env.reset()["observation", "state"].shape
    torch.Size([2, 39])
"""

from __future__ import annotations

import functools

from torchrl.envs import EnvBase

from .base import batched
from .metaworld_env import MetaWorldConfig, make_env

__all__ = ["make_batched_env"]


def make_batched_env(
    task: str,
    num_envs: int,
    config: MetaWorldConfig | None = None,
    *,
    parallel: bool = False,
    device=None,
    **overrides,
) -> EnvBase:
    """``num_envs`` copies of one task, stepped together (``ParallelEnv`` if ``parallel``)."""
    factory = functools.partial(make_env, task, config, device=device, **overrides)
    return batched(factory, num_envs, parallel=parallel, device=device)
