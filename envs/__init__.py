"""Benchmark environments: the 50 Meta-World v3 tasks, and a point mass, as TorchRL envs.

Installed as ``vlar_torchrl.envs`` (the folder ``envs/`` of the repository). Importing it
configures headless MuJoCo rendering first (EGL unless ``MUJOCO_GL`` is set, see
:mod:`.headless`), before any of its modules imports ``mujoco``. Each benchmark is
described by an object of the :class:`vlar_torchrl.benchmarks.Benchmark` protocol:
:class:`MetaWorldBenchmark` (``"metaworld"``, :mod:`.benchmark`) and
:class:`PointMassBenchmark` (``"point-mass"``, :mod:`.point_mass`). The Meta-World
tasks are also registered as Gymnasium envs, ``gymnasium.make("vlar/reach-v3")`` (see
:mod:`.gym_env`).
"""

from __future__ import annotations

from .headless import configure_headless_rendering

configure_headless_rendering()  # before anything below imports mujoco

from .base import BenchmarkBase  # noqa: E402
from .batched import make_batched_env  # noqa: E402
from .benchmark import MetaWorldBenchmark  # noqa: E402
from .gym_env import MetaWorldGymEnv, gym_id, register_gym_envs  # noqa: E402
from .metaworld_env import MAX_EPISODE_STEPS, MetaWorldConfig, MetaWorldEnv, make_env  # noqa: E402
from .point_mass import PointMassBenchmark, PointMassConfig, PointMassEnv  # noqa: E402
from .rendering import CAMERAS  # noqa: E402
from .sim_state import SIM_STATE_DIM  # noqa: E402
from .tasks import (  # noqa: E402
    MW_DEV,
    all_tasks,
    instruction_for,
    resolve_tasks,
    suite_names,
    task_index,
)

__all__ = [
    "BenchmarkBase",
    "CAMERAS",
    "MAX_EPISODE_STEPS",
    "MW_DEV",
    "MetaWorldBenchmark",
    "MetaWorldConfig",
    "MetaWorldEnv",
    "MetaWorldGymEnv",
    "PointMassBenchmark",
    "PointMassConfig",
    "PointMassEnv",
    "SIM_STATE_DIM",
    "all_tasks",
    "configure_headless_rendering",
    "gym_id",
    "instruction_for",
    "make_batched_env",
    "make_env",
    "register_gym_envs",
    "resolve_tasks",
    "suite_names",
    "task_index",
]

register_gym_envs()  # gymnasium.make("vlar/reach-v3")
