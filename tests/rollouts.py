"""The drifting expert's rollouts on reach with every outcome kept, for the tests that
need failures next to successes (the outcome split, the outcome value)."""

from __future__ import annotations

from pathlib import Path

from vlar_torchrl.envs import MetaWorldConfig
from vlar_torchrl.trainers.collect import CollectConfig, collect


def drifting_rollouts(
    out: Path, episodes_per_task: int = 6, num_envs: int = 3, seed: int = 1, **env
) -> Path:
    """Collect into ``out``; the defaults are the cheapest set with both outcomes (fixed by
    the seed). ``env``: :class:`MetaWorldConfig` options (no rendering, 150 steps)."""
    env = MetaWorldConfig(**{"render": False, "max_steps": 150, **env})
    cfg = CollectConfig(
        suite="reach",
        policy="drifting-expert",
        keep="all",
        episodes_per_task=episodes_per_task,
        max_attempts=1,
        num_envs=num_envs,
        seed=seed,
        out=out,
        env=env,
    )
    collect(cfg, progress=False)
    return out
