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
from dataclasses import asdict

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase, SerialEnv

from .names import resolve_names
from .parallel import InterruptibleParallelEnv

__all__ = ["BenchmarkBase", "TaskEnv", "batched"]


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


class TaskEnv(EnvBase):
    """What the task envs (Meta-World, point-mass) share: their specs (an observation
    ``state``, the frame ``image`` when ``config.render``, the instruction, ``success``,
    ``episode_seed``, ``step_count``, ``sim_state`` with ``config.return_sim_state``; the
    reset reads ``episode_seed`` and ``sim_state``) and their layout seeds."""

    _has_dynamic_specs = False

    def _start(self, config_type, config, overrides: dict, device):
        """The env's config (``config`` or the defaults, ``overrides`` applied, validated),
        after ``EnvBase.__init__`` with batch size ``()``."""
        config = config_type(**{**asdict(config or config_type()), **overrides})
        config.validate()
        super().__init__(device=device or "cpu", batch_size=torch.Size([]))
        return config

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _episode_seed_of(self, seed) -> int:
        """The layout seed a reset asks for, or one drawn from the env's generator."""
        if seed is None:
            return int(self._rng.integers(0, 2**31 - 1))
        return int(torch.as_tensor(seed).reshape(-1)[0])

    def _observation_td(self, obs: dict, success: bool, steps: int, sim_state) -> TensorDict:
        """The observation of the specs: ``obs``, the instruction, the flags, and
        ``sim_state()`` (a float64 vector) with ``config.return_sim_state``."""
        out = {
            "observation": obs,
            "language_instruction": self.instruction,
            "success": torch.tensor([success]),
            "episode_seed": torch.tensor([self._episode_seed], dtype=torch.int64),
            "step_count": torch.tensor([steps], dtype=torch.int64),
        }
        if self.config.return_sim_state:
            out["sim_state"] = torch.from_numpy(sim_state())
        td = TensorDict(out, batch_size=[])
        return td if self.device == torch.device("cpu") else td.to(self.device)

    def _make_task_specs(self, state_dim: int, action_dim: int, sim_state_dim: int, **extra):
        """The specs; ``extra``: observation entries after ``state`` (name -> dim)."""
        cfg, dev = self.config, self.device
        vector = lambda n, dtype=torch.float32: Unbounded(shape=(n,), dtype=dtype, device=dev)  # noqa: E731
        flag = lambda: Categorical(2, shape=(1,), dtype=torch.bool, device=dev)  # noqa: E731
        observation = Composite(state=vector(state_dim), device=dev)
        for name, dim in extra.items():
            observation[name] = vector(dim)
        if cfg.render:
            size = cfg.image_size
            observation["image"] = Bounded(
                0, 255, shape=(3, size, size), dtype=torch.uint8, device=dev
            )
        spec = Composite(
            observation=observation,
            language_instruction=NonTensor(shape=(), example_data=self.instruction, device=dev),
            success=flag(),
            episode_seed=vector(1, torch.int64),
            step_count=vector(1, torch.int64),
            device=dev,
        )
        # what reset reads from its input: TorchRL's transforms and batched envs pass on
        # to reset only the keys declared here (undeclared ones were silently dropped)
        state = Composite(episode_seed=vector(1, torch.int64), device=dev)
        if cfg.return_sim_state:
            spec["sim_state"] = vector(sim_state_dim, torch.float64)
            state["sim_state"] = spec["sim_state"].clone()
        self.observation_spec, self.state_spec = spec, state
        self.action_spec = Bounded(-1.0, 1.0, shape=(action_dim,), dtype=torch.float32, device=dev)
        self.reward_spec = vector(1)
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), device=dev)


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
