"""A scripted expert whose worker dies on given episodes: for the backend tests.

``make_policy(task, env, kill_seed=s, marker=path)`` kills its own process (SIGKILL, as
the OOM killer or a segfault would) at the first step of the episode of layout seed ``s``,
once: the marker file records that it happened, so the retry runs normally.
``raise_seed=s`` raises an exception at every attempt of that episode, as a simulator
that fails on one layout would; ``fail_build=True`` fails the factory itself, and
``fail_task=t`` fails it once for task ``t`` (the marker file records it);
``nan_seed=s`` writes NaN actions on the episode of layout seed ``s``, and
``shape_seed=s`` actions of a wrong shape, as a broken base policy would.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from vlar_torchrl.policies import ScriptedExpert


class CrashingExpert(TensorDictModuleBase):
    def __init__(
        self,
        task: str,
        kill_seed: int,
        raise_seed: int,
        marker: str,
        nan_seed: int = -1,
        shape_seed: int = -1,
    ):
        super().__init__()
        self.expert = ScriptedExpert(task)
        self.kill_seed, self.raise_seed, self.marker = kill_seed, raise_seed, Path(marker)
        self.nan_seed, self.shape_seed = nan_seed, shape_seed
        self.in_keys = list(self.expert.in_keys) + ["episode_seed"]
        self.out_keys = list(self.expert.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        seeds = tensordict.get("episode_seed").reshape(-1).tolist()
        if self.kill_seed in seeds and not self.marker.exists():
            self.marker.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        if self.raise_seed in seeds:
            raise RuntimeError(f"simulated simulator failure on layout {self.raise_seed}")
        out = self.expert(tensordict)
        if self.nan_seed in seeds:
            out.set("action", torch.full_like(out.get("action"), float("nan")))
        if self.shape_seed in seeds:
            action = out.get("action")
            out.set("action", torch.zeros(*action.shape[:-1], action.shape[-1] + 1))
        return out


def make_policy(
    task,
    env,
    kill_seed: int = -1,
    raise_seed: int = -1,
    marker: str = "",
    fail_build=False,
    fail_task: str = "",
    nan_seed: int = -1,
    shape_seed: int = -1,
):
    if fail_build:  # as a factory whose saved model cannot be loaded fails, in its job
        raise RuntimeError("simulated failure of the policy factory (fail_build)")
    if task == fail_task and not Path(marker).exists():  # once: a rerun goes through
        Path(marker).write_text(str(os.getpid()))
        raise RuntimeError(f"simulated failure of the policy factory on {task} (fail_task)")
    return CrashingExpert(task, kill_seed, raise_seed, marker, nan_seed, shape_seed)
