"""Benchmarks: what evaluation, collection, the pipeline and the report need of a world.

A *benchmark* is an object of the :class:`Benchmark` protocol: its tasks and named suites,
its environment config (a dataclass) and ``make_env``, each task's language instruction,
its scripted expert (if it has one) and its difficulty groups. The evaluation runner
(``vlar eval --benchmark NAME``), the backends' workers, collection (``vlar collect``),
the pipeline (``vlar run``) and the report's difficulty rows all reach the world through
one; none of them names Meta-World. Benchmarks are registered by name:

* ``"metaworld"``: the 50 Meta-World v3 tasks (:mod:`vlar_torchrl.envs.benchmark`), the
  default everywhere;
* ``"point-mass"``: a point mass in the plane with a scripted expert and two tasks
  (:mod:`vlar_torchrl.envs.point_mass`), small enough for tests and examples.

:func:`register_benchmark` adds one (an object, or an import path loaded when first used);
an installed package may declare one under the entry-point group
``vlar_torchrl.benchmarks`` instead (:data:`ENTRY_POINT_GROUP`). :func:`get_benchmark`
finds one by name or by import path ``package.module:attribute`` (what the command line
and worker processes can always import). ``docs/extending.md`` adds a benchmark step by
step.

Examples:
    >>> bench = get_benchmark("point-mass")
    >>> isinstance(bench, Benchmark), bench.default_suite, bench.resolve_tasks("easy")
    (True, 'pm-dev', ['point-reach'])
    >>> benchmark_names()
    ['metaworld', 'point-mass']
    >>> get_benchmark("nosuch")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: unknown benchmark 'nosuch': choose one of metaworld, point-mass (or ...
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, Callable, Protocol, runtime_checkable

from .import_path import import_attribute

__all__ = [
    "DEFAULT_BENCHMARK",
    "ENTRY_POINT_GROUP",
    "Benchmark",
    "benchmark_names",
    "env_config_for",
    "get_benchmark",
    "missing_members",
    "policy_factory",
    "register_benchmark",
]

#: the benchmark of every config that names none (every run written before benchmarks)
DEFAULT_BENCHMARK = "metaworld"
#: the entry-point group of installed packages' benchmarks (name -> ``module:attribute``)
ENTRY_POINT_GROUP = "vlar_torchrl.benchmarks"


@runtime_checkable
class Benchmark(Protocol):
    """What the runner, the backends, collection, the pipeline and the report use of a world.

    **Attributes.**

    * ``name``: the registered name (``vlar eval --benchmark NAME``).
    * ``config_type``: the env config, a dataclass of everything but the task (its
      fields are the ``--env.FIELD`` flags), with ``validate()`` (raising ``ValueError``
      naming the problem) and a field ``max_steps`` (the episode step limit: the runner's
      rollout length). The conventional fields, where the benchmark has what they switch:
      ``render`` and ``image_size`` (observations carry ``("observation", "image")``,
      uint8 ``[3, S, S]``), ``return_sim_state`` (the exact state, below),
      ``terminate_on_success`` and ``steps_after_success`` (read by collection). A policy
      factory's ``env_requirements`` name fields of it (``{"render": True}``, the
      reasoner's ``{"return_sim_state": True}``); one the config lacks is an error.
    * ``default_suite``: the suite run when none is named.
    * ``fps``: control steps per second (the LeRobot datasets' ``fps``).
    * ``state_dim``, ``action_names``: the widths of ``("observation", "state")`` and of
      ``"action"`` (one name per action dimension), the dataset features.

    **Tasks.** ``tasks()`` gives every task name; ``suites()`` the named groups (name ->
    task names); ``resolve_tasks(spec)`` turns a suite, a task or a comma-separated list of
    either into task names (in order, no duplicates), and raises ``ValueError`` for an
    unknown name, listing the valid ones; ``instruction_for(task)`` is the task's language
    instruction (the datasets' ``task`` string); ``difficulty_groups()`` are the suites
    that sort tasks by difficulty (the report's per-group rows, ``{}`` for none);
    ``expert(task, **options)`` is the task's scripted expert as a TensorDict policy
    (``options``: at least ``noise_std`` and ``seed``, as ``vlar collect --action-noise``
    uses them), or ``None`` when the benchmark has none (``--policy expert`` is then an
    error).

    **Environments.** ``make_env(task, config=None, *, seed=None, device=None,
    **overrides)`` builds one unbatched TorchRL env (``overrides`` replace fields of
    ``config``); ``make_batched_env(task, num_envs, config=None, *, parallel=False,
    device=None, **overrides)`` builds ``num_envs`` of them stepped together (TorchRL's
    ``SerialEnv``, or ``ParallelEnv`` if ``parallel``; the factory must pickle). Keys
    follow ``torchrl.data.vla``: ``("observation", "state")`` float32,
    ``"language_instruction"``, ``"action"`` float32 in ``[-1, 1]``, ``"reward"``,
    ``"success"`` bool ``[1]``, ``"done"``/``"terminated"``/``"truncated"``,
    ``"episode_seed"`` and ``"step_count"`` int64 ``[1]``.

    **The save/restore contract** (what makes evaluations reproducible and the simulator
    usable as a world model):

    * *layouts*: ``env.reset(TensorDict({"episode_seed": [s]}))`` starts the layout of
      seed ``s``, the same initial state for the same ``(task, s)`` in every process, and
      under the same actions the same trajectory bit for bit; a reset without one draws a
      seed from the env's generator (``env.set_seed``). Observations carry the
      ``"episode_seed"`` they run. The runner runs episode ``e`` on seed ``seed + e``.
    * ``"episode_seed"`` (and ``"sim_state"``) are declared in the env's ``state_spec``,
      so TorchRL transforms and batched envs pass them on to ``reset``.
    * *exact state*: with ``config.return_sim_state``, observations carry ``"sim_state"``
      (a float tensor of one fixed width per benchmark) and
      ``env.reset(TensorDict({"sim_state": v}))`` restores it exactly (a replay from a
      restored state equals the original bit for bit), into any env of the same task;
      ``env.restore_state(v)`` does the same without computing an observation, and the
      static ``type(env).layout_key(v) -> bytes`` names the scene that must match for a
      restore to skip rebuilding it (the simulator world model keeps one env per key).
      Restoring a state of another task raises ``ValueError``.

    **The 3D scene** (optional): ``scene_poses(task, states) -> {frame: [T, 7]}`` turns an
    episode's ``[T, state_dim]`` states into the poses of named frames (position ``x, y,
    z``, unit quaternion ``x, y, z, w``, in a fixed ``world`` frame), which the evaluation
    log writes for Foxglove's 3D panel (``/tf``, ``/scene``); ``{}`` (or no such method):
    the log has no scene.

    :class:`vlar_torchrl.envs.BenchmarkBase` provides ``resolve_tasks``,
    ``make_batched_env``, ``suites`` (one ``all``), ``difficulty_groups`` (none) and
    ``expert`` (none) from the rest.
    """

    name: str
    config_type: type
    default_suite: str
    fps: int
    state_dim: int
    action_names: tuple[str, ...]

    def tasks(self) -> Sequence[str]: ...

    def suites(self) -> dict[str, Sequence[str]]: ...

    def resolve_tasks(self, spec: str | Sequence[str]) -> list[str]: ...

    def instruction_for(self, task: str) -> str: ...

    def difficulty_groups(self) -> dict[str, Sequence[str]]: ...

    def expert(self, task: str, **options) -> Any | None: ...

    def make_env(self, task: str, config=None, *, seed=None, device=None, **overrides): ...

    def make_batched_env(
        self, task: str, num_envs: int, config=None, *, parallel=False, device=None, **overrides
    ): ...


_MEMBERS = (
    "name",
    "config_type",
    "default_suite",
    "fps",
    "state_dim",
    "action_names",
    "tasks",
    "suites",
    "resolve_tasks",
    "instruction_for",
    "difficulty_groups",
    "expert",
    "make_env",
    "make_batched_env",
)


def missing_members(obj) -> list[str]:
    """The members of :class:`Benchmark` that ``obj`` lacks (empty: it is one)."""
    return [m for m in _MEMBERS if not hasattr(obj, m)]


# ---------------------------------------------------------------- built-in benchmarks
def _metaworld_expert(task: str, noise_std: float = 0.0, seed: int = 0):
    from vlar_torchrl.policies.expert import ScriptedExpert

    return ScriptedExpert(task, noise_std=noise_std, seed=seed)


def _metaworld() -> Benchmark:
    from vlar_torchrl.envs.benchmark import MetaWorldBenchmark

    return MetaWorldBenchmark(expert=_metaworld_expert)


def _point_mass() -> Benchmark:
    from vlar_torchrl.envs.point_mass import PointMassBenchmark

    return PointMassBenchmark()


#: name -> a benchmark, or what loads it (a zero-argument function or an import path)
_REGISTRY: dict[str, Any] = {"metaworld": _metaworld, "point-mass": _point_mass}
_LOADED: dict[str, Benchmark] = {}


def _checked(obj, where: str) -> Benchmark:
    missing = missing_members(obj)
    if missing:
        raise TypeError(
            f"{where} is not a benchmark: it lacks {', '.join(missing)} (see "
            "vlar_torchrl.benchmarks.Benchmark)"
        )
    return obj


def _materialise(obj, where: str) -> Benchmark:
    """``obj``, or what it builds when it is a class or a zero-argument function."""
    if isinstance(obj, type) or (callable(obj) and missing_members(obj)):
        obj = obj()
    return _checked(obj, where)


def _import(path: str) -> Benchmark:
    obj = import_attribute(path, f"benchmark {path!r}")
    return _materialise(obj, f"benchmark {path!r}")


def register_benchmark(name: str, benchmark, *, replace: bool = False) -> None:
    """Make ``benchmark`` available as ``name`` (``vlar eval --benchmark NAME``).

    Args:
        name: the name; it must be the benchmark's ``name``.
        benchmark: a :class:`Benchmark` (or a class or zero-argument function returning
            one), or an import path ``package.module:attribute`` of any of these, imported
            when it is first used.
        replace: replace a benchmark already registered under ``name``.

    Worker processes (``--backend process``, ``ray``) start with only the built-in
    benchmarks: register yours in the module that defines its env config (workers import
    it to read the run's config), or run it by import path (``--benchmark pkg.mod:BENCH``).
    """
    if not replace and name in _REGISTRY:
        raise ValueError(
            f"a benchmark named {name!r} is already registered (pass replace=True to replace it)"
        )
    if not isinstance(benchmark, str):
        benchmark = _materialise(benchmark, f"{benchmark!r}")
        if benchmark.name != name:
            raise ValueError(f"benchmark {benchmark!r} is named {benchmark.name!r}, not {name!r}")
    elif ":" not in benchmark:
        raise ValueError(f"an import path is 'package.module:attribute', got {benchmark!r}")
    _REGISTRY[name] = benchmark
    _LOADED.pop(name, None)


def _entry_points() -> dict:
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def benchmark_names() -> list[str]:
    """The registered benchmarks' names (and installed packages' entry points), sorted."""
    return sorted(set(_REGISTRY) | set(_entry_points()))


def get_benchmark(name: str | Benchmark = DEFAULT_BENCHMARK) -> Benchmark:
    """The benchmark registered as ``name``, or at the import path ``package.module:attr``.

    Raises:
        ValueError: for an unknown name, listing the registered ones.
    """
    if not isinstance(name, str):
        return _checked(name, f"{name!r}")
    if name in _LOADED:
        return _LOADED[name]
    if name in _REGISTRY:
        entry = _REGISTRY[name]
        if isinstance(entry, str):
            bench = _import(entry)
        else:
            bench = _materialise(entry, f"benchmark {name!r}")
        if bench.name != name:
            raise ValueError(f"benchmark {name!r} loads one named {bench.name!r}")
        _LOADED[name] = bench
        return bench
    if ":" in name:
        return _import(name)
    declared = _entry_points().get(name)
    if declared is not None:
        bench = _materialise(declared.load(), f"benchmark {name!r} ({declared.value})")
        _LOADED[name] = bench
        return bench
    raise ValueError(
        f"unknown benchmark {name!r}: choose one of {', '.join(benchmark_names())} (or "
        "register it with vlar_torchrl.benchmarks.register_benchmark), or give an import "
        "path 'package.module:attribute'"
    )


def env_config_for(benchmark: Benchmark, env, default=None):
    """``env`` as an instance of ``benchmark.config_type``.

    ``env`` may already be one (returned as is), a dict of its fields (a saved
    ``config.json``), or another benchmark's config: the default Meta-World config of
    :class:`~vlar_torchrl.evaluation.EvalConfig` when a run names another benchmark.
    Then the fields that differ from ``default`` (an instance of ``env``'s type; its
    type's defaults when ``None``) are carried over; one the benchmark's config lacks is
    a ``ValueError`` naming it.
    """
    target = benchmark.config_type
    if isinstance(env, target):
        return env
    if isinstance(env, dict):
        return target(**env)
    if not dataclasses.is_dataclass(env):
        raise TypeError(f"env must be a {target.__name__}, got {type(env).__name__}")
    base = default if default is not None else type(env)()
    changed = {
        f.name: getattr(env, f.name)
        for f in dataclasses.fields(env)
        if getattr(env, f.name) != getattr(base, f.name, dataclasses.MISSING)
    }
    known = {f.name for f in dataclasses.fields(target)}
    unknown = sorted(set(changed) - known)
    if unknown:
        raise ValueError(
            f"benchmark {benchmark.name!r} has no env option {', '.join(unknown)}; its "
            f"options ({target.__name__}): {', '.join(sorted(known))}"
        )
    return target(**changed)


def policy_factory(benchmark: Benchmark, spec: str) -> Callable:
    """The policy factory ``spec`` for ``benchmark``: ``"expert"`` is the benchmark's
    scripted expert, anything else comes from
    :func:`~vlar_torchrl.policies.load_policy_factory` (a registered name or an import
    path)."""
    if spec == "expert":
        sample = benchmark.expert(benchmark.resolve_tasks(benchmark.default_suite)[0])
        if sample is None:
            raise ValueError(
                f"benchmark {benchmark.name!r} has no scripted expert: choose another --policy"
            )

        def expert(task: str, env=None, **options):
            return benchmark.expert(task, **options)

        expert.__name__ = f"{benchmark.name}_expert"
        expert.forwards_to = type(sample)  # its options are the expert class's
        return expert
    from vlar_torchrl.policies import load_policy_factory

    return load_policy_factory(spec)
