"""A collection's tasks collected side by side in worker processes (``vlar collect --workers``).

:func:`~vlar_torchrl.trainers.collect.collect` gathers each task into a LeRobot dataset of
its own in the staging folder, from seeds fixed by the task alone, and merges them when
every task is done. The tasks are therefore independent jobs: :func:`collect_tasks` runs
them in ``workers`` ``spawn`` processes (one thread each on two cores, see
:func:`~vlar_torchrl.worker_processes.worker_threads`) and hands each task's counts back
as it finishes, so that the caller marks it done at once. What is collected is the same,
episode for episode, for any number of workers; only the wall time changes.

TorchRL's ``MultiSyncCollector`` steps several envs of one task in worker processes and
merges their frames into one stream, with each env drawing its own layouts; here each
task must keep its own seeded layouts and its own dataset, so the jobs are whole tasks
and the scheduling is the standard library's process pool.

Example:
    >>> from vlar_torchrl.trainers.collect_workers import collect_tasks
    >>> list(collect_tasks([], None, None, workers=2))  # nothing to collect
    []
"""

from __future__ import annotations

import multiprocessing as mp
import queue as queue_module
from collections.abc import Callable, Iterator
from pathlib import Path

from vlar_torchrl.worker_processes import environ_set, init_worker, worker_environ, worker_threads

__all__ = ["collect_tasks"]

#: one task's collection: ``(task, cfg, staging folder of the task, seed, bar) -> counts``
TaskJob = Callable[..., dict]

_PROGRESS: mp.Queue | None = None  # in a worker: where its bar updates go


class _QueueBar:
    """The part of a tqdm bar a task's collection uses, forwarded to the parent's bar."""

    def __init__(self, messages):
        self._messages = messages

    def update(self, n: int = 1) -> None:
        self._messages.put(("update", n))

    def write(self, text: str) -> None:
        self._messages.put(("write", text))


def _init(threads: int, environ: dict, messages) -> None:
    global _PROGRESS
    import datasets

    init_worker(threads, environ)
    datasets.disable_progress_bars()  # as in the parent: a bar per saved episode buries ours
    _PROGRESS = messages


def _run(job: TaskJob, task: str, cfg, part: Path, seed: int) -> dict:  # in a worker
    return job(task, cfg, part, seed, _QueueBar(_PROGRESS))


def _forward(messages, bar) -> None:
    while True:
        try:
            kind, value = messages.get(timeout=0.1)
        except queue_module.Empty:
            return
        if kind == "update":
            bar.update(value)
        else:
            bar.write(value)


def collect_tasks(
    jobs: list[tuple[TaskJob, str, Path, int]], cfg, bar, *, workers: int
) -> Iterator[tuple[str, dict]]:
    """Run each ``(job, task, part, seed)`` of ``jobs`` (``job(task, cfg, part, seed, bar)``
    collects ``task`` into the dataset folder ``part``) and yield ``(task, counts)`` as each
    task finishes: in this process one after another when ``workers`` is 1 (or one task is
    left), else in ``workers`` worker processes, whose bar updates reach ``bar``. A task
    that raises stops the collection (the others are stopped too) with its error; the
    tasks already yielded stay done."""
    if not jobs:
        return
    if workers <= 1 or len(jobs) == 1:
        for job, task, part, task_seed in jobs:
            yield task, job(task, cfg, part, task_seed, bar)
        return
    n = min(workers, len(jobs))
    threads = worker_threads(n)
    context = mp.get_context("spawn")
    messages = context.Queue()
    environ = worker_environ(threads)
    with environ_set(environ):  # math libraries read their thread counts as they load
        pool = context.Pool(n, initializer=_init, initargs=(threads, environ, messages))
    try:
        pending = {
            task: pool.apply_async(_run, (job, task, cfg, part, task_seed))
            for job, task, part, task_seed in jobs
        }
        while pending:
            _forward(messages, bar)
            for task in [t for t, result in pending.items() if result.ready()]:
                counts = pending.pop(task).get()  # a worker's exception is raised here
                _forward(messages, bar)
                yield task, counts
        pool.close()
        pool.join()
    finally:
        pool.terminate()  # an error or an interrupt stops the other tasks now
        messages.close()
