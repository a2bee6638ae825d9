"""A Ctrl-C in the middle of a training run, for the tests of resumed trainers."""

from __future__ import annotations

from contextlib import contextmanager

import pytest
from vlar_torchrl.trainers import run_dir


@contextmanager
def interrupted_after(steps: int):
    """Runs the block with the trainers' progress bar raising ``KeyboardInterrupt`` after
    ``steps`` optimiser steps (as Ctrl-C would), checks that it was raised, and restores
    the progress bar."""
    real_tqdm = run_dir.tqdm

    class Interrupt(real_tqdm):
        done = 0

        def update(self, n=1):
            super().update(n)
            Interrupt.done += n
            if Interrupt.done == steps:
                raise KeyboardInterrupt

    run_dir.tqdm = Interrupt
    try:
        with pytest.raises(KeyboardInterrupt):
            yield
    finally:
        run_dir.tqdm = real_tqdm
