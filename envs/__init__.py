"""Benchmark environments: the 50 Meta-World v3 tasks as TorchRL environments.

Installed as ``vlar_torchrl.envs`` (the folder ``envs/`` of the repository).
"""

from __future__ import annotations

from .batched import make_batched_env
from .metaworld_env import MAX_EPISODE_STEPS, MetaWorldConfig, MetaWorldEnv, make_env
from .rendering import CAMERAS
from .sim_state import SIM_STATE_DIM
from .tasks import MW_DEV, all_tasks, instruction_for, resolve_tasks, suite_names, task_index

__all__ = [
    "CAMERAS",
    "MAX_EPISODE_STEPS",
    "MW_DEV",
    "MetaWorldConfig",
    "MetaWorldEnv",
    "SIM_STATE_DIM",
    "all_tasks",
    "instruction_for",
    "make_batched_env",
    "make_env",
    "resolve_tasks",
    "suite_names",
    "task_index",
]
