"""Worker processes of the project's parallel stages: their thread counts and set-up.

The evaluation's ``process`` and ``ray`` backends (:mod:`vlar_torchrl.evaluation.backends`)
and a collection's tasks collected side by side (``vlar collect --workers``) start
``spawn`` worker processes. Each must use its share of the cores (math libraries read
their thread counts before torch loads, so the counts travel in the environment), see the
parent's offline and rendering settings, and end when its parent does.

Examples:
    >>> from vlar_torchrl.worker_processes import worker_environ, worker_threads
    >>> worker_threads(10**6)  # more workers than cores: one thread each
    1
    >>> worker_environ(1)["OMP_NUM_THREADS"]
    '1'
"""

from __future__ import annotations

import contextlib
import os
import threading
import time

import torch

__all__ = ["environ_set", "init_worker", "worker_environ", "worker_threads"]

_THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def init_worker(threads: int, environ: dict) -> None:
    """Worker set-up: the parent's thread count and offline settings; leave with it."""
    os.environ.update(environ)
    torch.set_num_threads(threads)
    parent = os.getppid()

    def orphaned():  # a worker whose job was killed must not linger
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=orphaned, daemon=True).start()


def worker_threads(workers: int, per_cpu_task: bool = False) -> int:
    """Math threads per worker: this process's torch thread count, at most the cores
    available here divided among ``workers`` (one for a Ray task, which holds one CPU).
    More threads than cores spin against each other: measured on 2 cores, 2 workers
    with 2 threads each spent 2.5 times as long per search outside the world model as
    with 1."""
    if per_cpu_task:
        return 1
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(torch.get_num_threads(), cores // max(1, workers)))


def worker_environ(threads: int) -> dict:
    """What a worker inherits: the offline and rendering settings, and its thread count
    for every math library. OpenMP must know it before torch loads: a worker left with
    OpenMP's default (all cores) runs convolutions on two threads, and the waiting thread
    spins on the core the other worker needs (measured: 2 workers on 2 cores were slower
    than 1)."""
    keys = ("HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE", "MUJOCO_GL", "PYOPENGL_PLATFORM")
    environ = {k: os.environ[k] for k in keys if k in os.environ}
    environ.update({k: str(threads) for k in (*_THREAD_VARIABLES, "VLAR_NUM_THREADS")})
    return environ


@contextlib.contextmanager
def environ_set(values: dict):
    """``os.environ`` updated while worker processes start (they copy it), then restored."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
