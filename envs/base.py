"""Defaults shared by benchmark implementations (see :class:`vlar_torchrl.benchmarks.Benchmark`).

A benchmark is any object with the members the :class:`~vlar_torchrl.benchmarks.Benchmark`
protocol lists; :class:`BenchmarkBase` fills in those that follow from the others, so a
new benchmark defines its tasks, their instructions and ``make_env``, and inherits task
and suite resolution, batched environments, "no difficulty groups" and "no scripted
expert". This module depends on TorchRL only (no simulator).

Examples:
    >>> class Tiny(BenchmarkBase):
    ...     name, default_suite = "tiny", "all"
    ...     def tasks(self):
    ...         return ("a", "b")
    ...     def suites(self):
    ...         return {"all": ("a", "b")}
    >>> Tiny().resolve_tasks("all,a")
    ['a', 'b']
    >>> Tiny().resolve_tasks("c")
    Traceback (most recent call last):
    ...
    ValueError: unknown task or suite 'c' of benchmark 'tiny'. Valid suites: all. Valid tasks: a, b.
"""

from __future__ import annotations

import functools

from torchrl.envs import EnvBase, SerialEnv

from .names import resolve_names
from .parallel import InterruptibleParallelEnv

__all__ = ["BenchmarkBase", "batched"]


def batched(factory, num_envs: int, *, parallel: bool = False, device=None) -> EnvBase:
    """``num_envs`` envs built by ``factory()``, stepped together: ``SerialEnv``, or
    ``ParallelEnv`` (spawned worker processes, so ``factory`` must pickle; workers that
    leave Ctrl-C to this process, :class:`.parallel.InterruptibleParallelEnv`) if
    ``parallel``."""
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    cls = InterruptibleParallelEnv if parallel else SerialEnv
    kwargs = {"mp_start_method": "spawn"} if parallel else {}
    return cls(num_envs, factory, device=device, **kwargs)


class BenchmarkBase:
    """What a benchmark can inherit.

    A subclass sets the attributes ``name``, ``config_type``, ``default_suite``,
    ``fps``, ``state_dim`` and ``action_names``, and defines ``tasks()``,
    ``instruction_for(task)`` and ``make_env(task, config=None, *, seed=None,
    device=None, **overrides)``; it overrides ``suites()``, ``difficulty_groups()`` and
    ``expert(task, **options)`` when it has suites, difficulty groups or a scripted expert.
    """

    name: str = "unnamed"
    default_suite: str = "all"
    fps: int = 30

    def __repr__(self) -> str:
        return f"<benchmark {self.name!r}>"

    def tasks(self) -> tuple[str, ...]:
        raise NotImplementedError

    def suites(self) -> dict[str, tuple[str, ...]]:
        """Named groups of tasks; by default one suite ``all`` of every task."""
        return {"all": tuple(self.tasks())}

    def difficulty_groups(self) -> dict[str, tuple[str, ...]]:
        """Suites that sort the tasks by difficulty (the report's per-group rows); none."""
        return {}

    def expert(self, task: str, **options):
        """The scripted expert of ``task`` as a TensorDict policy; None: there is none."""
        return None

    def scene_poses(self, task: str, states) -> dict:
        """The poses of the scene's frames along ``[T, state_dim]`` states; none here."""
        return {}

    def normalise_task(self, name: str) -> str:
        """A task name as the user may write it -> the canonical name (unchanged here)."""
        return name.strip()

    def resolve_tasks(self, spec: str | list[str] | tuple[str, ...]) -> list[str]:
        """A suite, a task or a comma-separated list of either -> task names, in order,
        without duplicates; an unknown name is a ``ValueError`` listing the valid ones."""
        suites = self.suites()
        return resolve_names(
            spec,
            suites,
            tuple(self.tasks()),
            self.normalise_task,
            benchmark=self.name,
            empty_hint=f" ({', '.join(suites)})",
        )

    def make_env(self, task: str, config=None, *, seed=None, device=None, **overrides) -> EnvBase:
        raise NotImplementedError

    def make_batched_env(
        self,
        task: str,
        num_envs: int,
        config=None,
        *,
        parallel: bool = False,
        device=None,
        **overrides,
    ) -> EnvBase:
        """``num_envs`` envs of ``task`` stepped together (``ParallelEnv`` if ``parallel``)."""
        factory = functools.partial(self.make_env, task, config, device=device, **overrides)
        return batched(factory, num_envs, parallel=parallel, device=device)
