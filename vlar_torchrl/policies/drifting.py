"""A weak base policy: Meta-World's scripted expert, consistently a little off.

VLAs rarely fail by wild actions; they fail by small errors that are *consistent*: every
step is a bit off in the same way, nothing looks ahead, and the error ends up as a missed
grasp or a goal just out of reach. :class:`DriftingExpert` mimics that on top of the
scripted expert with a per-episode drift (an offset of where the hand goes, and/or a
bias on the action), per-step noise and an optional gain error, so that the reasoner
(MCTS + world model + value) has a base policy to improve on.

With its defaults it succeeds on about half of the ``mw-dev`` episodes, partially on
every task (see :data:`DEFAULT_POSITION_DRIFT`).

Examples:
    >>> from vlar_torchrl.envs import make_env
    >>> from vlar_torchrl.policies import DriftingExpert, ScriptedExpert
    >>> env = make_env("reach", render=False, terminate_on_success=False)
    >>> weak = DriftingExpert("reach", drift=0.3, noise_std=0.1, seed=0)
    >>> td = env.rollout(100, weak)
    >>> td["action"].shape
    torch.Size([100, 4])
    >>> d = weak.drift_at(episode_seed=int(td["episode_seed"][0]))
    >>> d.shape, bool(d[3] == 0)  # xyz bias, and no gripper drift by default
    ((4,), True)
    >>> plain = DriftingExpert("reach", drift=0.0, noise_std=0.0, position_drift=0.0)
    >>> a = plain(td[:5].clone())["action"]
    >>> bool((a == ScriptedExpert("reach")(td[:5].clone())["action"]).all())
    True
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data.vla import ACTION_KEY, STATE_KEY

from .expert import ScriptedExpert

__all__ = [
    "DEFAULT_DRIFT",
    "DEFAULT_NOISE_STD",
    "DEFAULT_POSITION_DRIFT",
    "DRIFT_DISTRIBUTIONS",
    "DriftingExpert",
]

#: Default bias on the xyz action (RMS norm over episodes, action units). The expert is
#: a P-controller whose gain ``p`` ranges from 5 to 25 across tasks, so an action bias
#: ``b`` becomes a position error ``b / p``: it breaks the low-gain tasks (reach, push,
#: pick-place) long before it bites on the others. Off by default; see the position drift.
DEFAULT_DRIFT = 0.0
#: Default standard deviation of the per-step Gaussian action noise.
DEFAULT_NOISE_STD = 0.1
#: Default position drift (RMS norm over episodes of the hand's offset from every target
#: the expert aims at, in meters), with the default ``drift_dist="exponential"``. Calibrated
#: with ``vlar eval --suite mw-dev --episodes 20`` (500 steps): 54% overall success
#: (scripted expert: 98%), partial on every task: 10-25% on pick-place, peg-insert-side
#: and push, 45% on reach, 70-95% on the tolerant door, drawer, button and window tasks.
DEFAULT_POSITION_DRIFT = 0.07
#: How the per-episode drift is drawn, see :class:`DriftingExpert`.
DRIFT_DISTRIBUTIONS = ("normal", "exponential", "sphere")

# The drift generator is seeded by (seed, episode_seed, _DRIFT_STREAM, task): its third
# word is never a step count, so it never coincides with a noise stream (seed,
# episode_seed, step) (NumPy's SeedSequence ignores trailing zeros: (seed, episode_seed)
# alone would equal step 0's noise).
_DRIFT_STREAM = 2**32 - 1
_SEED_MASK = 0x7FFFFFFF


def _number(name: str, value, *, minimum: float | None = None, positive: bool = False) -> float:
    """``value`` as a finite float, or a ValueError that names the argument."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(number):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if positive and number <= 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    if minimum is not None and number < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value!r}")
    return number


class DriftingExpert(TensorDictModuleBase):
    """The scripted expert with a persistent per-episode drift, noise and a gain error.

    ``action = clip(gain * expert_xyz ++ expert_gripper + drift(t) + noise(t), -1, 1)``
    where ``expert`` is :class:`ScriptedExpert`'s (clipped, noise-free) action, computed
    on a hand position shifted by the position drift.

    * **Position drift** (``position_drift``, meters; the default failure mode): the
      expert is shown the hand where it is *not*, offset by a per-episode vector ``e``,
      so the hand settles at ``target + e`` for every target it aims at: grasps land off
      centre, goals are missed by a little, whatever the task's controller gain. It
      mimics a VLA whose spatial grounding is consistently a bit off.
    * **Action drift** (``drift``, action units): a bias added to the xyz action, in the
      same direction as ``e``. A P-controller of gain ``p`` settles ``drift / p`` away
      from its target (``p`` is 5 to 25 depending on the task).
    * **Drift distribution**: the drift vector is drawn once per episode from a generator
      seeded by ``(seed, task, episode_seed)``; ``drift`` and ``position_drift`` are its
      RMS norm over episodes. Its direction is uniform; its norm is exponential with
      ``drift_dist="exponential"`` (default: many layouts nearly right, a few far off,
      so every task fails on some layouts and succeeds on others), that of a Gaussian
      vector ``N(0, x**2 / 3 * I3)`` with ``"normal"``, and exactly ``x`` with ``"sphere"``.
      With ``drift_period`` the drift slowly rotates (constant norm) in a random plane,
      one turn every ``drift_period`` steps; ``None`` keeps it constant.
    * **Gripper drift** (``gripper_drift``): a per-episode bias on the gripper action, of
      random sign and RMS ``gripper_drift`` (its norm drawn like the xyz drift's); 0 by
      default.
    * **Noise** (``noise_std``): Gaussian on all 4 dimensions, seeded by
      ``(seed, episode_seed, step)`` like :class:`ScriptedExpert`'s.
    * **Gain** (``gain``): multiplies the expert's xyz action before the bias is added;
      ``< 1`` undershoots (sluggish), ``> 1`` overshoots.

    Drift and noise are functions of ``(seed, task, episode_seed, step_count)`` and of
    nothing else: an episode's actions do not depend on its batch slot or on the batching,
    and the policy keeps no state, so a planner may query it at any (real or imagined)
    state in any order. :meth:`drift_at` and :meth:`position_drift_at` give the drift
    of any episode and step.

    Reads ``("observation", "state")`` ``[*B, 39]``, ``"episode_seed"`` and ``"step_count"``
    ``[*B, 1]`` (as written by :class:`~vlar_torchrl.envs.MetaWorldEnv`; only those that
    the options need); writes ``"action"`` ``[*B, 4]``.

    Args:
        task: the Meta-World v3 task whose expert to run.
        drift: RMS norm of the xyz action bias, in action units (actions lie in
            ``[-1, 1]``; 1 moves the hand about 1 cm per step).
        noise_std: standard deviation of the per-step Gaussian noise.
        seed: seed of the drift and the noise (an integer >= 0).
        position_drift: RMS norm of the hand's offset from its targets, in meters.
        drift_dist: ``"exponential"``, ``"normal"`` or ``"sphere"``, see above.
        drift_period: steps per turn of a slowly rotating drift; ``None`` for a constant one.
        gripper_drift: RMS of the per-episode bias on the gripper action.
        gain: factor on the expert's xyz action.
    """

    def __init__(
        self,
        task: str,
        drift: float = DEFAULT_DRIFT,
        noise_std: float = DEFAULT_NOISE_STD,
        seed: int = 0,
        *,
        position_drift: float = DEFAULT_POSITION_DRIFT,
        drift_dist: str = "exponential",
        drift_period: float | None = None,
        gripper_drift: float = 0.0,
        gain: float = 1.0,
    ):
        super().__init__()
        self.drift = _number("drift", drift, minimum=0.0)
        self.noise_std = _number("noise_std", noise_std, minimum=0.0)
        self.position_drift = _number("position_drift", position_drift, minimum=0.0)
        self.gripper_drift = _number("gripper_drift", gripper_drift, minimum=0.0)
        self.gain = _number("gain", gain, minimum=0.0)
        if drift_dist not in DRIFT_DISTRIBUTIONS:
            raise ValueError(
                f"drift_dist must be one of {', '.join(map(repr, DRIFT_DISTRIBUTIONS))}, "
                f"got {drift_dist!r}"
            )
        self.drift_dist = drift_dist
        self.drift_period = (
            None if drift_period is None else _number("drift_period", drift_period, positive=True)
        )
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        self.seed = int(seed)
        self.expert = ScriptedExpert(task)
        self.task = self.expert.task
        from vlar_torchrl.envs import task_index

        self._task_id = task_index(self.task)
        self._drifts = bool(self.drift or self.gripper_drift or self.position_drift)
        needs_seed = self._drifts or bool(self.noise_std)
        moves = bool(self.drift or self.position_drift) and self.drift_period is not None
        needs_step = bool(self.noise_std) or moves
        self.in_keys = (
            [STATE_KEY]
            + (["episode_seed"] if needs_seed else [])
            + (["step_count"] if needs_step else [])
        )
        self.out_keys = [ACTION_KEY]
        self._episode_cache: dict[int, tuple[np.ndarray, np.ndarray, float, float]] = {}

    def extra_repr(self) -> str:
        return (
            f"task={self.task!r}, drift={self.drift}, noise_std={self.noise_std}, "
            f"seed={self.seed}, position_drift={self.position_drift}, "
            f"drift_dist={self.drift_dist!r}, drift_period={self.drift_period}, "
            f"gripper_drift={self.gripper_drift}, gain={self.gain}"
        )

    # ------------------------------------------------------------------ drift
    def _episode(self, episode_seed: int) -> tuple[np.ndarray, np.ndarray, float, float]:
        """The episode's drift direction at step 0 and second axis of its rotation plane
        (unit vectors), its magnitude factor (RMS 1 over episodes) and its gripper drift."""
        key = int(episode_seed) & _SEED_MASK
        cached = self._episode_cache.get(key)
        if cached is not None:
            return cached
        rng = np.random.default_rng([self.seed, key, _DRIFT_STREAM, self._task_id])
        g = rng.standard_normal(3)
        w = rng.standard_normal(3)
        z = float(rng.standard_normal())
        x = float(rng.standard_exponential())
        u = g / np.linalg.norm(g)
        v = w - (w @ u) * u
        v = v / np.linalg.norm(v)
        if self.drift_dist == "normal":
            scale = float(np.linalg.norm(g)) / math.sqrt(3.0)
            grip = self.gripper_drift * z
        elif self.drift_dist == "exponential":
            scale = x / math.sqrt(2.0)
            grip = self.gripper_drift * (1.0 if z >= 0 else -1.0) * scale
        else:
            scale = 1.0
            grip = self.gripper_drift * (1.0 if z >= 0 else -1.0)
        if len(self._episode_cache) >= 4096:
            self._episode_cache.clear()
        self._episode_cache[key] = cached = (u, v, scale, grip)
        return cached

    def _direction(self, episode_seed: int, step: int) -> tuple[np.ndarray, float, float]:
        u, v, scale, grip = self._episode(episode_seed)
        if self.drift_period is None:
            return u, scale, grip
        angle = 2.0 * math.pi * float(step) / self.drift_period
        return math.cos(angle) * u + math.sin(angle) * v, scale, grip

    def drift_at(self, episode_seed: int, step: int = 0) -> np.ndarray:
        """The bias (xyz, gripper) added to the expert's action at ``step`` of an episode.

        Noise and clipping come on top. Constant over the episode unless ``drift_period``.
        """
        direction, scale, grip = self._direction(episode_seed, step)
        return np.concatenate([self.drift * scale * direction, [grip]])

    def position_drift_at(self, episode_seed: int, step: int = 0) -> np.ndarray:
        """Where (xyz, meters) the hand ends up relative to the targets the expert aims at.

        The expert is shown the hand position minus this offset. Same direction as
        :meth:`drift_at`'s xyz bias.
        """
        direction, scale, _ = self._direction(episode_seed, step)
        return self.position_drift * scale * direction

    # --------------------------------------------------------------- forward
    def _get(self, tensordict: TensorDictBase, key: str, n: int) -> list[int]:
        if key not in tensordict.keys():
            raise KeyError(
                f"DriftingExpert needs {key!r} in the tensordict to seed its drift and noise "
                "per episode; MetaWorldEnv writes it"
            )
        values = tensordict.get(key).reshape(-1).tolist()
        if len(values) != n:
            raise ValueError(f"{key!r} holds {len(values)} values for a batch of {n}")
        return [int(x) for x in values]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not (self._drifts or self.noise_std or self.gain != 1.0):
            return self.expert(tensordict)  # the plain expert, bit for bit
        state = tensordict.get(STATE_KEY)
        n = state.reshape(-1, state.shape[-1]).shape[0]
        seeds = self._get(tensordict, "episode_seed", n) if "episode_seed" in self.in_keys else []
        steps = self._get(tensordict, "step_count", n) if "step_count" in self.in_keys else [0] * n
        if self.position_drift:
            offsets = np.stack([self.position_drift_at(s, t) for s, t in zip(seeds, steps)])
            offsets = torch.as_tensor(offsets, dtype=state.dtype, device=state.device)
            shifted = state.detach().reshape(n, -1).clone()
            if shifted.shape[-1] == 39:
                shifted[:, 0:3] -= offsets  # the hand position
                shifted[:, 18:21] -= offsets  # ... and the previous frame's
            view = TensorDict({STATE_KEY: shifted.reshape(state.shape)}, batch_size=[])
            expert_action = self.expert(view).get(ACTION_KEY)
        else:
            expert_action = self.expert(tensordict).get(ACTION_KEY)
        actions = expert_action.detach().cpu().double().reshape(-1, 4).numpy().copy()
        actions[:, :3] *= self.gain
        if self.drift or self.gripper_drift:
            actions += np.stack([self.drift_at(s, t) for s, t in zip(seeds, steps)])
        if self.noise_std:
            noise = np.stack(
                [
                    np.random.default_rng([self.seed, s & _SEED_MASK, t]).standard_normal(4)
                    for s, t in zip(seeds, steps)
                ]
            )
            actions += self.noise_std * noise
        actions = np.clip(actions, -1.0, 1.0).astype(np.float32)
        action = torch.from_numpy(actions).reshape(expert_action.shape).to(expert_action.device)
        tensordict.set(ACTION_KEY, action)
        return tensordict
