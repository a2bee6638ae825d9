"""Batches of Meta-World environments through TorchRL's ``SerialEnv`` / ``ParallelEnv``.

Examples:
    >>> from vlar_torchrl.envs import make_batched_env
    >>> env = make_batched_env("reach", num_envs=2, render=False)
    >>> env.reset()["observation", "state"].shape
    torch.Size([2, 39])
"""

from __future__ import annotations

import functools

from torchrl.envs import EnvBase, ParallelEnv, SerialEnv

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
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    factory = functools.partial(make_env, task, config, device=device, **overrides)
    cls = ParallelEnv if parallel else SerialEnv
    kwargs = {"mp_start_method": "spawn"} if parallel else {}
    return cls(num_envs, factory, device=device, **kwargs)
