"""Meta-World's scripted experts as TensorDict policies.

Examples:
    >>> from vlar_torchrl.envs import make_env
    >>> from vlar_torchrl.policies import ScriptedExpert
    >>> env = make_env("reach", render=False)
    >>> expert = ScriptedExpert("reach")
    >>> td = env.rollout(200, expert)
    >>> bool(td["next", "success"].any())
    True
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data.vla import ACTION_KEY, STATE_KEY

__all__ = ["ScriptedExpert"]


class ScriptedExpert(TensorDictModuleBase):
    """The scripted expert of one Meta-World task, optionally with Gaussian action noise.

    Reads ``("observation", "state")`` ``[*B, 39]`` and writes ``"action"`` ``[*B, 4]``.
    Meta-World's experts are per-observation NumPy code, so the batch is looped over here;
    they are a data source and a reference, not part of any hot path.

    Noise is drawn from a generator seeded by ``(seed, episode_seed, step)`` read from the
    tensordict, so an episode's noisy actions do not depend on which batch slot or worker
    runs it (TorchRL's ``AdditiveGaussianModule`` draws from the global RNG, which would
    tie the noise to the batching).

    Args:
        task: the Meta-World v3 task whose expert to run.
        noise_std: standard deviation of the Gaussian noise added to each action dimension
            (actions are then clipped to ``[-1, 1]``). 0 gives the plain expert.
        seed: seed of the noise.
    """

    def __init__(self, task: str, noise_std: float = 0.0, seed: int = 0):
        super().__init__()
        from metaworld.policies import ENV_POLICY_MAP

        from vlar_torchrl.envs import resolve_tasks

        (self.task,) = resolve_tasks(task)
        if noise_std < 0 or not np.isfinite(noise_std):
            raise ValueError(f"noise_std must be a finite number >= 0, got {noise_std}")
        self.noise_std = float(noise_std)
        self.seed = int(seed)
        self._policy = ENV_POLICY_MAP[self.task]()
        self.in_keys = [STATE_KEY] + (["episode_seed", "step_count"] if noise_std else [])
        self.out_keys = [ACTION_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(STATE_KEY)
        if state.shape[-1] != 39:
            raise ValueError(
                f"{STATE_KEY} must hold Meta-World's 39-float state, got shape {tuple(state.shape)}"
            )
        flat = state.detach().cpu().double().reshape(-1, 39).numpy()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # experts warn on every step that they clip
            actions = np.stack([self._policy.get_action(obs) for obs in flat])
        if self.noise_std:
            actions = actions + self.noise_std * self._noise(tensordict, flat.shape[0])
        actions = np.clip(actions, -1.0, 1.0).astype(np.float32)
        action = torch.from_numpy(actions).reshape(*state.shape[:-1], 4).to(state.device)
        tensordict.set(ACTION_KEY, action)
        return tensordict

    def _noise(self, tensordict: TensorDictBase, n: int) -> np.ndarray:
        for key in ("episode_seed", "step_count"):
            if key not in tensordict.keys():
                raise KeyError(
                    f"a noisy ScriptedExpert needs {key!r} in the tensordict to seed its "
                    "noise per episode; MetaWorldEnv writes both"
                )
        seeds = tensordict.get("episode_seed").reshape(-1).tolist()
        steps = tensordict.get("step_count").reshape(-1).tolist()
        return np.stack(
            [
                np.random.default_rng([self.seed, int(s) & 0x7FFFFFFF, int(t)]).standard_normal(4)
                for s, t in zip(seeds, steps)
            ]
        )
