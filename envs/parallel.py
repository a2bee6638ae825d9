"""TorchRL's ``ParallelEnv`` whose workers leave Ctrl-C to the parent.

A Ctrl-C in a terminal reaches every process of the foreground group: the evaluation and
each ``ParallelEnv`` worker. Workers that were still starting (unpickling their env
factory) then died with tracebacks of their own, and a parent interrupted while they
started left them orphaned ("FileNotFoundError" from ``SemLock._rebuild``, since the
parent's semaphores were gone), because TorchRL cleans up a failed start on
``Exception`` only, not on ``KeyboardInterrupt``.

:class:`InterruptibleParallelEnv` starts its workers with ``SIGINT`` blocked (a blocked
signal stays blocked across ``fork`` and ``exec``, so the workers never see one): the
parent alone handles a Ctrl-C, and closes its workers through TorchRL's own shutdown. A
Ctrl-C while the workers start takes effect as soon as they have started (the signal
waits, blocked, in the parent), or, where another thread of the parent took it, stops
the start and terminates the started workers before it propagates.

Examples:
    >>> import functools
    >>> from envs.point_mass import PointMassBenchmark
    >>> factory = functools.partial(PointMassBenchmark().make_env, "point-reach")
    >>> env = InterruptibleParallelEnv(2, factory, mp_start_method="spawn")
    >>> env.reset()["observation", "state"].shape
    torch.Size([2, 6])
    >>> env.close()
"""

from __future__ import annotations

import signal
import threading

from torchrl.envs import ParallelEnv

__all__ = ["InterruptibleParallelEnv"]


class InterruptibleParallelEnv(ParallelEnv):
    """``ParallelEnv`` whose workers ignore Ctrl-C: the parent handles it and closes them."""

    def _start_workers(self) -> None:
        can_block = hasattr(signal, "pthread_sigmask") and (
            threading.current_thread() is threading.main_thread()
        )
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) if can_block else None
        try:
            super()._start_workers()
        except KeyboardInterrupt:  # taken by another thread: stop the start, quietly
            # TorchRL's own clean-up of a failed start sends "close" to workers that may
            # not have their "init" yet, which they answer with a traceback; they hold
            # nothing to save yet, so they are terminated
            self._terminate_and_join_workers(self._workers, timeout=2.0)
            for channel in self.parent_channels:
                channel.close()
            self.parent_channels, self._workers = [], []
            self.is_closed = True
            raise
        finally:
            if previous is not None:  # a Ctrl-C held back meanwhile is raised here
                signal.pthread_sigmask(signal.SIG_SETMASK, previous)
