"""Meta-World v3 as a benchmark: what the runner, collection, the pipeline and the report use.

:class:`MetaWorldBenchmark` implements :class:`vlar_torchrl.benchmarks.Benchmark` (a
structural protocol: nothing is imported from the library) with the project's Meta-World
environments; it is registered as ``"metaworld"``, the default benchmark everywhere.

Examples:
    >>> bench = MetaWorldBenchmark()
    >>> bench.name, bench.default_suite, bench.config_type.__name__
    ('metaworld', 'mw-dev', 'MetaWorldConfig')
    >>> bench.resolve_tasks("reach,push")
    ['reach-v3', 'push-v3']
    >>> list(bench.difficulty_groups())
    ['easy', 'medium', 'hard', 'very_hard']
    >>> env = bench.make_env("reach", render=False, return_sim_state=True)
    >>> env.reset()["sim_state"].shape
    torch.Size([512])
"""

from __future__ import annotations

from typing import Callable

from .base import BenchmarkBase
from .batched import make_batched_env
from .metaworld_env import STATE_DIM, MetaWorldConfig, make_env
from .metaworld_scene import scene_poses
from .tasks import all_tasks, instruction_for, resolve_tasks, suite_names

__all__ = ["DIFFICULTY_GROUPS", "MetaWorldBenchmark"]

#: LeRobot's Meta-World difficulty groups, in the order the report shows them.
DIFFICULTY_GROUPS = ("easy", "medium", "hard", "very_hard")


class MetaWorldBenchmark(BenchmarkBase):
    """The 50 Meta-World v3 tasks (:mod:`.tasks`) on :class:`~.metaworld_env.MetaWorldEnv`.

    Args:
        expert: ``expert(task, **options) -> policy`` of the scripted experts; the
            environments do not depend on the policy library, so the registry
            (:mod:`vlar_torchrl.benchmarks`) passes Meta-World's scripted experts
            (:class:`vlar_torchrl.policies.ScriptedExpert`) in. ``None``: no expert.
    """

    name = "metaworld"
    config_type = MetaWorldConfig
    default_suite = "mw-dev"
    fps = 80  # Meta-World's control rate
    state_dim = STATE_DIM
    action_names = ("dx", "dy", "dz", "gripper")

    def __init__(self, expert: Callable | None = None):
        self._expert = expert

    def tasks(self) -> tuple[str, ...]:
        return all_tasks()

    def suites(self) -> dict[str, tuple[str, ...]]:
        return {name: tuple(resolve_tasks(name)) for name in suite_names()}

    def resolve_tasks(self, spec) -> list[str]:
        return resolve_tasks(spec)  # task names may omit "-v3"

    def instruction_for(self, task: str) -> str:
        return instruction_for(task)

    def difficulty_groups(self) -> dict[str, tuple[str, ...]]:
        known = suite_names()
        return {g: tuple(resolve_tasks(g)) for g in DIFFICULTY_GROUPS if g in known}

    def expert(self, task: str, **options):
        return None if self._expert is None else self._expert(task, **options)

    def scene_poses(self, task: str, states) -> dict:
        """The hand, the object and the goal (:func:`.metaworld_scene.scene_poses`)."""
        return scene_poses(task, states)

    def make_env(self, task: str, config=None, *, seed=None, device=None, **overrides):
        return make_env(task, config, seed=seed, device=device, **overrides)

    def make_batched_env(
        self, task: str, num_envs: int, config=None, *, parallel=False, device=None, **overrides
    ):
        return make_batched_env(
            task, num_envs, config, parallel=parallel, device=device, **overrides
        )
