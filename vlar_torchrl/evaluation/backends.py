"""Where evaluation episodes run: in this process, in worker processes, or on Ray.

An evaluation is cut into :class:`EpisodeJob` s: a wave of up to ``num_envs`` episodes of
one task, run together on one batched env of the run's benchmark (its
``make_batched_env``, see :mod:`vlar_torchrl.benchmarks`) by :func:`run_job` (a TorchRL
rollout, see :func:`~vlar_torchrl.evaluation.run_episodes`). A backend runs jobs and hands back
:class:`concurrent.futures.Future` s:

* ``serial``: in this process, one job after another;
* ``process``: ``workers`` worker processes (``spawn``), each keeping its envs and
  policies between jobs;
* ``ray``: Ray tasks on a local Ray instance (started here, ``workers`` CPUs) or on the
  cluster at ``ray_address``.

:func:`run_jobs` drives any backend: it keeps every worker busy, and a job that fails (its
worker process killed, an exception in the simulator or the policy) costs only its own
episodes: they are retried once, each alone, and an episode that fails again comes back
as a failure with the reason. Episode ``e`` of a task always runs the layout of seed
``seed + e`` in the same wave, so results are the same, episode for episode, whatever
the backend and the number of workers.

TorchRL's ``Evaluator``, ``MultiSyncCollector`` and ``RayCollector`` stream frames from
envs that reset themselves to layouts of their own and aggregate metrics; a dead worker
ends the whole collection. An evaluation whose episodes must run given layouts, come back
whole for the log, and be retried one by one needs episode-level jobs, so the jobs here
are TorchRL rollouts and the scheduling is the standard library's process pools and Ray's
task scheduler (nothing of our own beyond the retry rule).

Examples:
    >>> from vlar_torchrl.evaluation import EvalConfig
    >>> from vlar_torchrl.evaluation.backends import EpisodeJob, make_backend, run_jobs
    >>> cfg = EvalConfig(suite="reach", episodes=2, num_envs=2, log_images=False)
    >>> with make_backend("serial", cfg) as backend:
    ...     results = list(run_jobs(backend, [EpisodeJob("reach-v3", (0, 1))]))
    >>> [(r.episode_index, r.error, r.payload["success"]) for r in results]
    [(0, None, True), (1, None, True)]
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing as mp
import os
import sys
import time
import traceback
from collections.abc import Iterable, Iterator
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import torch

from vlar_torchrl.worker_processes import environ_set, init_worker, worker_environ, worker_threads

from .policy_env import policy_env_config

__all__ = [
    "BACKENDS",
    "EpisodeJob",
    "EpisodeOutcome",
    "make_backend",
    "run_job",
    "run_jobs",
    "worker_threads",
]

BACKENDS = ("serial", "process", "ray")


@dataclass(frozen=True)
class EpisodeJob:
    """Episodes ``episodes`` (indices) of ``task``, run together; ``attempt`` 0 or 1."""

    task: str
    episodes: tuple[int, ...]
    attempt: int = 0


@dataclass
class EpisodeOutcome:
    """One episode's result: ``payload`` (what the log needs) or ``error`` (the reason)."""

    task: str
    episode_index: int
    attempts: int
    payload: dict | None = None
    error: str | None = None


# ---------------------------------------------------------------- the job itself
class SetupError(Exception):
    """The env or the policy of a job could not be built: an error of the run's options,
    not of an episode, so :func:`run_jobs` raises the original error instead of retrying."""

    def __init__(self, error: BaseException):
        super().__init__(error)
        self.error = error


_CACHE: dict = {}  # per process: (config, task, n) -> (env, policy), reused between jobs


def _env_and_policy(cfg, task: str, n: int):
    from vlar_torchrl.benchmarks import policy_factory

    config = json.dumps(cfg.to_json(), sort_keys=True)  # a job's config arrives pickled anew
    key = (config, task, n)
    if key not in _CACHE:
        for old in [k for k in _CACHE if k[:2] != key[:2]]:
            env, _ = _CACHE.pop(old)
            _close(env)
        bench = cfg.get_benchmark()
        factory = policy_factory(bench, cfg.policy)
        kwargs = cfg.policy_kwargs()
        env_cfg = policy_env_config(cfg.env, factory, kwargs)
        env = bench.make_batched_env(task, n, env_cfg, parallel=cfg.parallel)
        _CACHE[key] = (env, factory(task, env, **kwargs))
    return _CACHE[key]


def _close(env) -> None:
    """Close ``env``, which may never have started: a batched env starts at its first
    reset and counts as closed until then, so an interrupt (Ctrl-C) before that reset
    would otherwise end in "trying to close a closed environment"."""
    env.close(raise_if_closed=False)


def close_cached() -> None:
    """Close the envs this process keeps between jobs."""
    while _CACHE:
        env, _ = _CACHE.popitem()[1]
        _close(env)


def run_job(cfg, job: EpisodeJob) -> list[dict]:
    """Run the episodes of ``job`` under the evaluation config ``cfg``; one payload each.

    A payload holds the episode's summary fields and the arrays the MCAP log writes
    (states, actions, rewards, successes, images, search records), as NumPy.
    """
    from .episodes import run_episodes
    from .search_log import search_records

    try:
        env, policy = _env_and_policy(cfg, job.task, len(job.episodes))
    except Exception as err:  # a bad option, a missing file: the run stops and says why
        raise SetupError(err) from err
    t0 = time.perf_counter()
    trajectories = run_episodes(
        env, policy, [cfg.seed + e for e in job.episodes], cfg.env.max_steps
    )
    seconds = (time.perf_counter() - t0) / len(job.episodes)
    out = []
    image_key = ("observation", "image")
    for traj in trajectories:
        success = traj.get(("next", "success")).reshape(-1)
        hits = success.nonzero()
        images = None
        if cfg.log_images and image_key in traj.keys(True):
            images = traj.get(image_key).to(torch.uint8).numpy()
        out.append(
            {
                "episode_seed": int(traj.get("episode_seed")[0]),
                "success": bool(success.any()),
                "length": int(traj.shape[0]),
                "return": float(traj.get(("next", "reward")).sum()),
                "first_success_step": int(hits[0]) + 1 if len(hits) else None,
                "wall_time_s": seconds,
                "states": traj.get(("observation", "state")).numpy(),
                "actions": traj.get("action").numpy(),
                "rewards": traj.get(("next", "reward")).reshape(-1).numpy(),
                "successes": success.numpy(),
                "images": images,
                "search": search_records(traj),
            }
        )
    return out


# ---------------------------------------------------------------- workers
def _process_job(cfg, job):  # in a worker process: the config is pickled once per job
    return run_job(cfg, job)


class _Backend:
    """``submit(job) -> Future``; ``capacity`` jobs at once; a context manager."""

    name = "serial"
    capacity = 1

    def __init__(self, cfg):
        self.cfg = cfg

    def submit(self, job: EpisodeJob) -> cf.Future:
        future: cf.Future = cf.Future()
        try:
            future.set_result(run_job(self.cfg, job))
        except Exception as err:  # a failing episode is recorded, the run goes on
            future.set_exception(err)
        return future

    def settle(self, future: cf.Future) -> None:
        """Called once a future is done, before the next submit."""

    def close(self) -> None:
        close_cached()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _ProcessBackend(_Backend):
    """``workers`` single-process pools: a killed worker breaks only its own pool, so the
    job it ran is known exactly, and the pool is started again for the next job."""

    name = "process"

    def __init__(self, cfg, workers: int):
        super().__init__(cfg)
        self.capacity = workers
        self._context = mp.get_context("spawn")
        self._pools: list[cf.ProcessPoolExecutor | None] = [None] * workers
        self._threads = worker_threads(workers)
        self._busy: dict[cf.Future, int] = {}

    def _pool(self, slot: int) -> cf.ProcessPoolExecutor:
        if self._pools[slot] is None:
            self._pools[slot] = cf.ProcessPoolExecutor(
                1,
                mp_context=self._context,
                initializer=init_worker,
                initargs=(self._threads, worker_environ(self._threads)),
            )
        return self._pools[slot]

    def submit(self, job: EpisodeJob) -> cf.Future:
        slot = next(s for s in range(self.capacity) if s not in self._busy.values())
        # a pool starts its process in its first submit
        with environ_set(worker_environ(self._threads)):
            future = self._pool(slot).submit(_process_job, self.cfg, job)
        self._busy[future] = slot
        return future

    def settle(self, future: cf.Future) -> None:
        slot = self._busy.pop(future)
        if isinstance(future.exception(), BrokenProcessPool):
            self._pools[slot].shutdown(wait=False, cancel_futures=True)
            self._pools[slot] = None

    def close(self) -> None:
        for pool in self._pools:
            if pool is None:
                continue
            processes = list((pool._processes or {}).values())  # no public handle
            for process in processes:  # an interrupted run stops its episodes now
                if process.is_alive():
                    process.terminate()
            pool.shutdown(wait=True, cancel_futures=True)
        self._pools = [None] * self.capacity


def _ray_job(cfg, job):  # a Ray task; Ray reuses its worker processes, and so the cache
    torch.set_num_threads(int(os.environ.get("VLAR_NUM_THREADS", "1")))
    return run_job(cfg, job)


class _RayBackend(_Backend):
    """Ray tasks (one CPU each) on a local instance or the cluster at ``address``."""

    name = "ray"

    def __init__(self, cfg, workers: int, address: str | None):
        super().__init__(cfg)
        try:
            import ray
        except ImportError as err:
            raise ValueError("the ray backend needs Ray: pip install 'vlar-torchrl[ray]'") from err
        self._ray = ray
        self.capacity = workers
        self._started = not ray.is_initialized()
        if self._started:
            env_vars = worker_environ(worker_threads(workers, per_cpu_task=True))
            if address is None:  # local workers import what this process imports
                env_vars["PYTHONPATH"] = os.pathsep.join(sys.path)
            ray.init(
                address=address,
                num_cpus=workers if address is None else None,
                include_dashboard=False,
                log_to_driver=False,
                runtime_env={"env_vars": env_vars},
            )
        # retries are ours (the same rule for every backend), not Ray's
        self._remote = ray.remote(num_cpus=1, max_retries=0)(_ray_job)
        self._cfg_ref = ray.put(cfg)
        self._refs: dict[cf.Future, object] = {}

    def submit(self, job: EpisodeJob) -> cf.Future:
        ref = self._remote.remote(self._cfg_ref, job)
        future = ref.future()
        self._refs[future] = ref
        return future

    def settle(self, future: cf.Future) -> None:
        self._refs.pop(future, None)

    def close(self) -> None:
        for ref in self._refs.values():
            self._ray.cancel(ref, force=True)
        self._refs.clear()
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()


def make_backend(name: str, cfg, workers: int = 1, ray_address: str | None = None) -> _Backend:
    """The backend ``name`` (one of :data:`BACKENDS`) for the evaluation config ``cfg``."""
    if name == "serial":
        return _Backend(cfg)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if name == "process":
        return _ProcessBackend(cfg, workers)
    if name == "ray":
        return _RayBackend(cfg, workers, ray_address)
    raise ValueError(f"unknown backend {name!r}: choose one of {', '.join(BACKENDS)}")


# ---------------------------------------------------------------- the retry rule
def _reason(err: BaseException) -> str:
    if isinstance(err, BrokenProcessPool):
        return "worker process died (killed, or crashed in native code)"
    name = type(err).__name__
    if name in ("WorkerCrashedError", "NodeDiedError", "ActorDiedError"):
        return f"Ray worker died ({name})"
    cause = getattr(err, "cause", None)  # a RayTaskError wraps the task's exception
    if cause is not None and name.startswith("RayTaskError"):
        err = cause
    last = traceback.format_exception_only(type(err), err)[-1].strip()
    return last[:500]


def run_jobs(backend: _Backend, jobs: Iterable[EpisodeJob]) -> Iterator[EpisodeOutcome]:
    """Run ``jobs`` on ``backend`` and yield each episode's outcome as its job finishes.

    A failed job's episodes are retried once, each alone; an episode whose retry fails
    too is yielded with ``error`` set (the reason) and the run goes on.
    """
    queue = list(jobs)
    running: dict[cf.Future, EpisodeJob] = {}
    try:
        while queue or running:
            while queue and len(running) < backend.capacity:
                job = queue.pop(0)
                running[backend.submit(job)] = job
            finished, _ = cf.wait(list(running), return_when=cf.FIRST_COMPLETED)
            for future in finished:
                job = running.pop(future)
                backend.settle(future)
                err = future.exception()
                cause = getattr(err, "cause", None)  # a RayTaskError wraps the job's error
                if isinstance(err, SetupError) or isinstance(cause, SetupError):
                    raise (err if isinstance(err, SetupError) else cause).error
                if err is None:
                    for index, payload in zip(job.episodes, future.result()):
                        yield EpisodeOutcome(job.task, index, job.attempt + 1, payload)
                elif job.attempt == 0:
                    retries = [EpisodeJob(job.task, (e,), attempt=1) for e in job.episodes]
                    queue[:0] = retries  # retried first, before the jobs not yet started
                else:
                    for index in job.episodes:
                        yield EpisodeOutcome(job.task, index, 2, error=_reason(err))
    finally:
        for future in running:
            future.cancel()
