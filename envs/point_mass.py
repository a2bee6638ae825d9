"""A point mass in the plane: a second, tiny benchmark (``"point-mass"``) with exact states.

The mass starts at a position and must reach a goal, both drawn from the episode seed;
in ``point-reach-wind`` a constant wind (also drawn from the seed) pushes it every step.
An action ``[2]`` in ``[-1, 1]`` moves it by ``0.1 * action`` (plus the wind); the
episode succeeds once the mass is within ``tolerance`` of the goal. Everything is float64
NumPy arithmetic, so a restored state replays bit for bit, and a scripted expert
(:class:`PointMassExpert`) solves every layout. It runs in microseconds per step, which is
what tests and examples of the runner, collection and the report need; it keeps the same
keys and the same save/restore contract as the Meta-World environments (see
:class:`vlar_torchrl.benchmarks.Benchmark`).

Examples:
    >>> from vlar_torchrl.envs.point_mass import PointMassBenchmark
    >>> bench = PointMassBenchmark()
    >>> bench.resolve_tasks("pm-dev")
    ['point-reach', 'point-reach-wind']
    >>> env = bench.make_env("point-reach", return_sim_state=True)
    >>> td = env.reset(TensorDict({"episode_seed": torch.tensor([3])}))
    >>> td["observation", "state"].shape, td["observation", "image"].shape
    (torch.Size([6]), torch.Size([3, 32, 32]))
    >>> rollout = env.rollout(50, bench.expert("point-reach"), tensordict=td, auto_reset=False)
    >>> bool(rollout["next", "success"].any())
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .base import BenchmarkBase, TaskEnv

__all__ = [
    "INSTRUCTIONS",
    "SIM_STATE_DIM",
    "PointMassBenchmark",
    "PointMassConfig",
    "PointMassEnv",
    "PointMassExpert",
]

#: task -> its language instruction
INSTRUCTIONS = {
    "point-reach": "Move the point to the goal",
    "point-reach-wind": "Move the point to the goal against the wind",
}
TASKS = tuple(INSTRUCTIONS)
MAX_EPISODE_STEPS = 1000
STATE_DIM = 6  # position (2), goal (2), wind (2)
ACTION_DIM = 2
#: ``[version, task_id, episode_seed, step_count, first_success_step (-1: none),
#: position (2), goal (2), wind (2)]``
SIM_STATE_DIM = 11
_VERSION = 1.0
#: distance moved per unit of action
STEP_SIZE = 0.1
_MAX_WIND = 0.03
_MIN_START_DISTANCE = 0.5


@dataclass
class PointMassConfig:
    """Options of a :class:`PointMassEnv` (everything but the task).

    Attributes:
        image_size: side of the square top-down image in pixels (16 to 224).
        render: whether observations carry ``("observation", "image")``.
        max_steps: step limit of an episode; ``truncated`` then.
        terminate_on_success: end the episode (``terminated``) once the goal is reached.
        steps_after_success: with ``terminate_on_success``, steps still taken after the
            first success before terminating.
        return_sim_state: add the exact state ``"sim_state"`` (float64 ``[11]``).
        tolerance: success radius around the goal.
    """

    image_size: int = 32
    render: bool = True
    max_steps: int = 50
    terminate_on_success: bool = True
    steps_after_success: int = 0
    return_sim_state: bool = False
    tolerance: float = 0.05

    def validate(self) -> None:
        if not isinstance(self.image_size, int) or not 16 <= self.image_size <= 224:
            raise ValueError(f"image size {self.image_size!r} is out of range: use 16 to 224")
        if not 1 <= self.max_steps <= MAX_EPISODE_STEPS:
            raise ValueError(
                f"max_steps={self.max_steps} is out of range: use 1 to {MAX_EPISODE_STEPS}"
            )
        if self.steps_after_success < 0:
            raise ValueError(f"steps_after_success must be >= 0, got {self.steps_after_success}")
        if not self.tolerance > 0:
            raise ValueError(f"tolerance must be > 0, got {self.tolerance}")


def _layout(task_id: int, episode_seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start, goal and wind of a layout: a function of the task and the episode seed."""
    rng = np.random.default_rng([task_id, int(episode_seed) & 0x7FFFFFFF])
    start = rng.uniform(-1.0, 1.0, 2)
    goal = rng.uniform(-1.0, 1.0, 2)
    while np.linalg.norm(goal - start) < _MIN_START_DISTANCE:
        goal = rng.uniform(-1.0, 1.0, 2)
    wind = rng.uniform(-_MAX_WIND, _MAX_WIND, 2) if TASKS[task_id].endswith("wind") else np.zeros(2)
    return start, goal, wind


class PointMassEnv(TaskEnv):
    """One point-mass task as a TorchRL environment, in the keys of the Meta-World envs.

    ``("observation", "state")`` float32 ``[6]`` (position, goal, wind),
    ``("observation", "image")`` uint8 ``[3, S, S]`` (top-down: the goal green, the mass
    red), ``"language_instruction"``, ``"action"`` float32 ``[2]`` in ``[-1, 1]``,
    ``"reward"`` (``exp(-distance to the goal)``), ``"success"``, ``"episode_seed"``,
    ``"step_count"``, the done flags and, with ``return_sim_state``, ``"sim_state"``.

    ``reset(TensorDict({"episode_seed": s}))`` starts the layout of seed ``s``; a reset
    without one draws a seed from the env's generator (:meth:`set_seed`);
    ``reset(TensorDict({"sim_state": v}))`` and :meth:`restore_state` restore a saved
    state exactly; :meth:`layout_key` names its layout (task, goal, wind).
    """

    def __init__(
        self,
        task: str,
        config: PointMassConfig | None = None,
        *,
        seed: int | None = None,
        device=None,
        **overrides,
    ):
        if task not in INSTRUCTIONS:
            raise ValueError(f"unknown point-mass task {task!r}; choose one of {', '.join(TASKS)}")
        config = self._start(PointMassConfig, config, overrides, device)
        self.task, self.task_id, self.config = task, TASKS.index(task), config
        self.instruction = INSTRUCTIONS[task]
        self._rng = np.random.default_rng(seed)
        self._pos, self._goal, self._wind = np.zeros(2), np.zeros(2), np.zeros(2)
        self._episode_seed, self._steps, self._first_success = 0, 0, -1
        if config.render:
            grid = (np.arange(config.image_size) + 0.5) / config.image_size * 2.0 - 1.0
            self._px, self._py = np.meshgrid(grid, -grid)  # row 0 is the top (y = 1)
        self._make_specs()

    def _make_specs(self) -> None:
        self._make_task_specs(STATE_DIM, ACTION_DIM, SIM_STATE_DIM)

    # ------------------------------------------------------------ exact state
    def _vector(self) -> np.ndarray:
        head = [_VERSION, self.task_id, self._episode_seed, self._steps, self._first_success]
        return np.concatenate([head, self._pos, self._goal, self._wind])

    def restore_state(self, sim_state: torch.Tensor) -> None:
        """Restore a saved ``"sim_state"`` exactly, without computing an observation."""
        v = sim_state.detach().cpu().to(torch.float64).numpy().reshape(-1)
        if v.size != SIM_STATE_DIM or not np.isfinite(v).all() or v[0] != _VERSION:
            raise ValueError(
                f"sim_state must be {SIM_STATE_DIM} finite values saved by a PointMassEnv, "
                f"got shape {tuple(sim_state.shape)}"
            )
        if int(v[1]) != self.task_id:
            raise ValueError(
                f"sim_state was saved from task {TASKS[int(v[1])]!r}, but this env runs "
                f"{self.task!r}; restore it into an env of the same task"
            )
        self._episode_seed, self._steps, self._first_success = int(v[2]), int(v[3]), int(v[4])
        self._pos, self._goal, self._wind = v[5:7].copy(), v[7:9].copy(), v[9:11].copy()

    @staticmethod
    def layout_key(sim_state: torch.Tensor) -> bytes:
        """The task and layout (goal, wind) of a saved state, as bytes."""
        v = sim_state.detach().cpu().to(torch.float64).numpy().reshape(-1)
        return v[1:2].tobytes() + v[7:11].tobytes()

    # ------------------------------------------------------------ torchrl API
    def _distance(self) -> float:
        return float(np.linalg.norm(self._pos - self._goal))

    def _render(self) -> torch.Tensor:
        image = np.full((3, *self._px.shape), 40, dtype=np.uint8)
        radius = max(self.config.tolerance, 2.5 / self.config.image_size)
        for point, color in ((self._goal, (60, 200, 60)), (self._pos, (220, 50, 50))):
            disc = (self._px - point[0]) ** 2 + (self._py - point[1]) ** 2 <= (2 * radius) ** 2
            image[:, disc] = np.asarray(color, dtype=np.uint8)[:, None]
        return torch.from_numpy(image)

    def _observation(self, success: bool) -> TensorDict:
        state = np.concatenate([self._pos, self._goal, self._wind])
        obs = {"state": torch.as_tensor(state, dtype=torch.float32)}
        if self.config.render:
            obs["image"] = self._render()
        return self._observation_td(obs, success, self._steps, self._vector)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        saved = None if tensordict is None else tensordict.get("sim_state", None)
        seed = None if tensordict is None else tensordict.get("episode_seed", None)
        if saved is not None:
            self.restore_state(saved)
        else:
            seed = self._episode_seed_of(seed)
            self._episode_seed, self._steps, self._first_success = seed, 0, -1
            self._pos, self._goal, self._wind = _layout(self.task_id, seed)
        out = self._observation(self._distance() <= self.config.tolerance)
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if action.numel() != ACTION_DIM:
            raise ValueError(
                f"action for {self.task} must have shape ({ACTION_DIM},) per env, got "
                f"{tuple(action.shape)}"
            )
        a = action.detach().cpu().numpy().astype(np.float64).reshape(ACTION_DIM)
        if not np.isfinite(a).all():
            raise ValueError(f"action {a.tolist()} for {self.task} holds NaN or inf")
        cfg = self.config
        if self._steps >= cfg.max_steps:
            raise RuntimeError(
                f"episode already has {self._steps} steps (max_steps={cfg.max_steps}); reset "
                "the env before stepping again"
            )
        self._pos = np.clip(self._pos + STEP_SIZE * np.clip(a, -1.0, 1.0) + self._wind, -1, 1)
        self._steps += 1
        distance = self._distance()
        success = distance <= cfg.tolerance
        if success and self._first_success < 0:
            self._first_success = self._steps
        terminated = (
            cfg.terminate_on_success
            and self._first_success >= 0
            and self._steps - self._first_success >= cfg.steps_after_success
        )
        truncated = self._steps >= cfg.max_steps and not terminated
        out = self._observation(success)
        dev = self.device
        out["reward"] = torch.tensor([np.exp(-distance)], dtype=torch.float32, device=dev)
        out["terminated"] = torch.tensor([terminated], device=dev)
        out["truncated"] = torch.tensor([truncated], device=dev)
        out["done"] = torch.tensor([terminated or truncated], device=dev)
        return out


class PointMassExpert(TensorDictModuleBase):
    """The scripted expert: the action that lands on the goal (against the wind), clipped.

    With ``noise_std``, Gaussian noise seeded by ``(seed, episode_seed, step_count)`` is
    added (as for Meta-World's experts, so the noise does not depend on the batching).
    """

    def __init__(self, task: str, noise_std: float = 0.0, seed: int = 0):
        super().__init__()
        if task not in INSTRUCTIONS:
            raise ValueError(f"unknown point-mass task {task!r}; choose one of {', '.join(TASKS)}")
        if noise_std < 0 or not np.isfinite(noise_std):
            raise ValueError(f"noise_std must be a finite number >= 0, got {noise_std}")
        self.task, self.noise_std, self.seed = task, float(noise_std), int(seed)
        self.in_keys = [("observation", "state")] + (
            ["episode_seed", "step_count"] if noise_std else []
        )
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(("observation", "state")).double()
        pos, goal, wind = state[..., 0:2], state[..., 2:4], state[..., 4:6]
        action = (goal - pos - wind) / STEP_SIZE
        if self.noise_std:
            seeds = tensordict.get("episode_seed").reshape(-1).tolist()
            steps = tensordict.get("step_count").reshape(-1).tolist()
            noise = [
                np.random.default_rng([self.seed, int(s) & 0x7FFFFFFF, int(t)]).standard_normal(2)
                for s, t in zip(seeds, steps)
            ]
            action = action + self.noise_std * torch.as_tensor(np.stack(noise)).reshape(
                action.shape
            )
        tensordict.set("action", action.clamp(-1.0, 1.0).float())
        return tensordict


class PointMassBenchmark(BenchmarkBase):
    """The point-mass tasks as a benchmark (registered as ``"point-mass"``)."""

    name = "point-mass"
    config_type = PointMassConfig
    default_suite = "pm-dev"
    fps = 20
    state_dim = STATE_DIM
    action_names = ("dx", "dy")

    def tasks(self) -> tuple[str, ...]:
        return TASKS

    def suites(self) -> dict[str, tuple[str, ...]]:
        return {"pm-dev": TASKS, "easy": ("point-reach",), "hard": ("point-reach-wind",)}

    def difficulty_groups(self) -> dict[str, tuple[str, ...]]:
        return {k: v for k, v in self.suites().items() if k in ("easy", "hard")}

    def instruction_for(self, task: str) -> str:
        (task,) = self.resolve_tasks(task)
        return INSTRUCTIONS[task]

    def expert(self, task: str, **options) -> PointMassExpert:
        return PointMassExpert(task, **options)

    def scene_poses(self, task: str, states) -> dict:
        """The mass and the goal, in the plane ``z = 0`` of the scene."""
        states = np.asarray(states, dtype=np.float64)
        if states.ndim != 2 or states.shape[1] != STATE_DIM:
            raise ValueError(f"point-mass states are [T, {STATE_DIM}], got {states.shape}")
        rest = np.tile([0.0, 0.0, 0.0, 0.0, 1.0], (len(states), 1))  # z, identity rotation
        return {
            "mass": np.concatenate([states[:, 0:2], rest], axis=1),
            "goal": np.concatenate([states[:, 2:4], rest], axis=1),
        }

    def make_env(self, task: str, config=None, *, seed=None, device=None, **overrides):
        return PointMassEnv(task, config, seed=seed, device=device, **overrides)
