"""Meta-World v3 tasks as TorchRL environments in TorchRL's VLA key convention.

Examples:
    >>> from vlar_torchrl.envs import make_env
    >>> env = make_env("reach", image_size=64)
    >>> td = env.reset()
    >>> td["observation", "image"].shape, td["observation", "state"].shape
    (torch.Size([3, 64, 64]), torch.Size([39]))
    >>> td["language_instruction"]
    'Reach a goal position'
    >>> td = env.rollout(5)
    >>> td["next", "success"].shape
    torch.Size([5, 1])
"""

from __future__ import annotations

import pickle
import warnings
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from . import sim_state as _sim_state
from .base import TaskEnv
from .rendering import SceneRenderer, check_camera
from .tasks import instruction_for, resolve_tasks, task_index

__all__ = ["MAX_EPISODE_STEPS", "MetaWorldConfig", "MetaWorldEnv", "make_env"]

#: Meta-World's own episode limit: step 501 raises inside Meta-World.
MAX_EPISODE_STEPS = 500
STATE_DIM = 39
ACTION_DIM = 4
AGENT_POS_DIM = 4  # LeRobot's Meta-World state: hand xyz, gripper opening


@dataclass
class MetaWorldConfig:
    """Options of a :class:`MetaWorldEnv` (everything but the task).

    Attributes:
        image_size: side of the square camera image in pixels (16 to 480).
        camera: Meta-World camera, see :data:`vlar_torchrl.envs.rendering.CAMERAS`.
        render: whether observations carry ``("observation", "image")``.
        render_quality: ``"fast"`` (no shadows, multisampling or reflections: about 5 ms
            per 64 px frame) or ``"full"`` (Meta-World's own look, LeRobot's frames).
        agent_pos: add LeRobot's Meta-World state ``("observation", "agent_pos")``,
            float32 ``[4]``: the hand position and the gripper opening (the first 4 of the
            39 state values), what LeRobot's policies read as ``observation.state``.
        max_steps: step limit of an episode (at most Meta-World's 500); ``truncated`` then.
        terminate_on_success: end the episode (``terminated``) once the task succeeded.
        steps_after_success: with ``terminate_on_success``, steps still taken after the
            first success before terminating (demonstrations cut "shortly after" success).
        return_sim_state: add the exact simulator state ``"sim_state"`` to observations.
    """

    #: options removed since, with the value every run saved before their removal holds
    #: (and ran with): the previous states and actions a world model read (BENCHMARKS.md
    #: section 1, "A world model that sees the previous steps": no gain)
    REMOVED_OPTIONS: ClassVar[dict] = {"state_history": 0}

    image_size: int = 64
    camera: str = "corner4"
    render: bool = True
    render_quality: str = "fast"
    agent_pos: bool = False
    max_steps: int = MAX_EPISODE_STEPS
    terminate_on_success: bool = True
    steps_after_success: int = 0
    return_sim_state: bool = False

    @classmethod
    def lerobot(cls, **overrides) -> MetaWorldConfig:
        """LeRobot's Meta-World observation convention (``lerobot.envs.metaworld``,
        ``obs_type="pixels_agent_pos"``): 480 px frames of its camera (``corner4`` here,
        the pose LeRobot moves its ``corner2`` to) at Meta-World's full render quality,
        and the 4-D ``agent_pos``. ``overrides`` replace fields (a smaller
        ``image_size``, say)."""
        convention = dict(image_size=480, camera="corner4", render_quality="full", agent_pos=True)
        return cls(**{**convention, **overrides})

    def validate(self) -> None:
        check_camera(self.camera, self.image_size, self.render_quality)
        if not 1 <= self.max_steps <= MAX_EPISODE_STEPS:
            raise ValueError(
                f"max_steps={self.max_steps} is out of range: Meta-World episodes have at "
                f"most {MAX_EPISODE_STEPS} steps; use 1 to {MAX_EPISODE_STEPS}"
            )
        if self.steps_after_success < 0:
            raise ValueError(f"steps_after_success must be >= 0, got {self.steps_after_success}")


class MetaWorldEnv(TaskEnv):
    """One Meta-World v3 task as a TorchRL environment.

    Keys follow ``torchrl.data.vla``: ``("observation", "image")`` uint8 ``[3, H, W]``
    upright, ``("observation", "state")`` float32 ``[39]``, ``"language_instruction"``
    (LeRobot's description of the task), ``"action"`` float32 ``[4]`` in ``[-1, 1]``,
    ``"reward"`` (Meta-World's shaped reward, 0 to 10), ``"success"``, ``"done"``,
    ``"terminated"``, ``"truncated"``. ``"episode_seed"`` int64 ``[1]`` names the layout of
    the current episode and ``"step_count"`` int64 ``[1]`` counts its steps.

    **Layouts.** Every episode's layout (object and goal positions) is a function of its
    episode seed: the same seed gives the same initial scene and, under the same actions,
    the same trajectory bit for bit. ``env.reset(TensorDict({"episode_seed": s}))`` picks a
    layout; a reset without one draws the next seed from the env's generator
    (:meth:`set_seed`). Automatic resets inside rollouts and collectors pass only
    ``"_reset"``, so they always draw a fresh seed. ``"episode_seed"`` (and ``"sim_state"``)
    are declared in the env's ``state_spec``, so a ``TransformedEnv`` (``InitTracker``,
    ``StepCounter``, ``Compose``...) and ``SerialEnv`` / ``ParallelEnv`` pass them on to
    the reset (TorchRL hands reset only the keys the ``state_spec`` declares).

    **Exact state.** With ``return_sim_state=True`` observations carry ``"sim_state"``
    (float64 ``[512]``, see :mod:`vlar_torchrl.envs.sim_state`), and
    ``env.reset(TensorDict({"sim_state": s}))`` restores it exactly: a replay from a
    restored state equals the original bit for bit.

    Args:
        task: a Meta-World v3 task name (the ``-v3`` suffix may be omitted).
        config: a :class:`MetaWorldConfig`; keyword arguments override its fields.
        seed: seed of the generator that draws episode seeds.
        device: device of the output tensors.
    """

    def __init__(
        self,
        task: str,
        config: MetaWorldConfig | None = None,
        *,
        seed: int | None = None,
        device: torch.device | str | None = None,
        **overrides,
    ):
        tasks = resolve_tasks(task)
        if len(tasks) != 1:
            raise ValueError(
                f"MetaWorldEnv runs one task, but {task!r} names {len(tasks)}; use "
                "SerialEnv/ParallelEnv (or vlar_torchrl.envs.make_batched_env) for several"
            )
        config = self._start(MetaWorldConfig, config, overrides, device)
        self.task = tasks[0]
        self.task_id = task_index(self.task)
        self.instruction = instruction_for(self.task)
        self.config = config

        from metaworld.env_dict import ALL_V3_ENVIRONMENTS, ML1_ARGS_KWARGS

        self._sim_cls = ALL_V3_ENVIRONMENTS[self.task]
        self._task_kwargs = {
            k: v for k, v in ML1_ARGS_KWARGS[self.task]["kwargs"].items() if k != "task_id"
        }
        self.sim = self._sim_cls()
        self.sim.max_path_length = MAX_EPISODE_STEPS
        self._renderer = (
            SceneRenderer(self.sim.model, config.image_size, config.camera, config.render_quality)
            if config.render
            else None
        )
        self._set_task()
        self._obs = np.zeros(STATE_DIM)
        self._episode_seed = 0
        self._first_success_step: int | None = None
        self._rng = np.random.default_rng(seed)
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        extra = {"agent_pos": AGENT_POS_DIM} if self.config.agent_pos else {}
        self._make_task_specs(STATE_DIM, ACTION_DIM, _sim_state.SIM_STATE_DIM, **extra)

    # ---------------------------------------------------------------- layouts
    def _set_task(self) -> None:
        from metaworld.types import Task

        space = self.sim._random_reset_space
        placeholder = (space.low + space.high) / 2  # replaced at the first reset
        data = dict(self._task_kwargs, rand_vec=placeholder, env_cls=self._sim_cls)
        data["partially_observable"] = False  # the goal is part of the state, as in MT1/MT50
        self.sim.set_task(Task(env_name=self.task, data=pickle.dumps(data)))

    def _reset_sim(self) -> np.ndarray:
        obs, _ = self.sim.reset()
        # Meta-World keeps _last_stable_obs from the previous episode until the first step
        self.sim._last_stable_obs = obs.copy()
        return obs

    def _reset_to_seed(self, episode_seed: int) -> np.ndarray:
        """Reset to the layout of ``episode_seed``, sampled by Meta-World's own reset code.

        Several tasks resample their layout until a constraint holds (goal far enough from
        the object...), so the sampling is left to Meta-World, driven by a generator seeded
        with ``(task, episode_seed)``; the accepted layout is then frozen.
        """
        sim = self.sim
        sim._freeze_rand_vec = False
        sim.seeded_rand_vec = True
        sim.np_random = np.random.default_rng([self.task_id, int(episode_seed) & 0x7FFFFFFF])
        obs = self._reset_sim()
        sim._freeze_rand_vec = True
        return obs

    def _set_layout(self, rand_vec: np.ndarray) -> np.ndarray:
        """Reset to a given layout (used when restoring a state saved on another layout)."""
        self.sim._last_rand_vec = np.asarray(rand_vec, dtype=np.float64).copy()
        self.sim._freeze_rand_vec = True
        return self._reset_sim()

    # ------------------------------------------------------------ torchrl API
    def _observation(self, success: bool) -> TensorDict:
        obs = {"state": torch.as_tensor(self._obs, dtype=torch.float32)}
        if self.config.agent_pos:
            obs["agent_pos"] = obs["state"][:AGENT_POS_DIM].clone()
        if self._renderer is not None:
            obs["image"] = torch.from_numpy(self._renderer.render(self.sim.data))
        steps = self.sim.curr_path_length
        capture = lambda: _sim_state.capture(self.sim, self.task_id, self._obs)  # noqa: E731
        return self._observation_td(obs, success, steps, capture)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        saved = None if tensordict is None else tensordict.get("sim_state", None)
        seed = None if tensordict is None else tensordict.get("episode_seed", None)
        if saved is not None:
            self.restore_state(saved)
            success = self._success_now()
        else:
            seed = self._episode_seed_of(seed)
            self._episode_seed = seed
            self._obs = self._reset_to_seed(seed)
            self._first_success_step = None
            success = False
            if self._renderer is not None:
                # Meta-World moves the goal marker (a site) at reset without recomputing
                # positions, so the first frame showed the previous episode's goal: the
                # frames of an episode depended on what the env ran before. Kinematics
                # only refreshes positions (not the solver's warm start): physics unchanged.
                import mujoco

                mujoco.mj_kinematics(self.sim.model, self.sim.data)
        out = self._observation(success)
        out.update(self.full_done_spec.zero())
        return out

    def restore_state(self, sim_state: torch.Tensor) -> None:
        """Restore an exact ``"sim_state"`` without computing an observation.

        ``reset(TensorDict({"sim_state": s}))`` does this and returns the observation; the
        simulator world model calls this directly, since it steps right after restoring.
        """
        vector = sim_state.detach().cpu().numpy().reshape(-1)
        if vector.size != _sim_state.SIM_STATE_DIM:
            raise ValueError(
                f"sim_state must have {_sim_state.SIM_STATE_DIM} values per env, got "
                f"shape {tuple(sim_state.shape)}"
            )
        layout = self.sim._last_rand_vec.copy()
        self._obs = _sim_state.restore(self.sim, self.task_id, vector, self._set_layout)
        if not np.array_equal(layout, self.sim._last_rand_vec):
            self._episode_seed = -1  # a layout restored from elsewhere: its seed is unknown
        self._first_success_step = None

    @staticmethod
    def layout_key(sim_state: torch.Tensor) -> bytes:
        """What must match for a restore to skip re-building the scene: the task and layout.

        Restoring a state of another layout resets the scene first (milliseconds); a world
        model keeping one env per layout restores in microseconds.
        """
        return _sim_state.layout_bytes(sim_state.detach().cpu().numpy().reshape(-1))

    def _success_now(self) -> bool:
        _, info = self.sim.evaluate_state(self._obs, np.zeros(ACTION_DIM, dtype=np.float32))
        return bool(info["success"])

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if action.shape[-1:] != (ACTION_DIM,) or action.numel() != ACTION_DIM:
            raise ValueError(
                f"action for {self.task} must have shape ({ACTION_DIM},) per env "
                f"(dx, dy, dz, gripper), got {tuple(action.shape)}"
            )
        action_np = action.detach().cpu().numpy().astype(np.float64).reshape(ACTION_DIM)
        if not np.isfinite(action_np).all():
            raise ValueError(
                f"action {action_np.tolist()} for {self.task} holds NaN or inf; the policy "
                "produced non-finite numbers"
            )
        if self.sim.curr_path_length >= self.config.max_steps:
            raise RuntimeError(
                f"episode already has {self.sim.curr_path_length} steps (max_steps="
                f"{self.config.max_steps}); reset the env before stepping again"
            )
        action_np = np.clip(action_np, -1.0, 1.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obs, reward, _, _, info = self.sim.step(action_np)
        self._obs = obs
        success = bool(info["success"])
        steps = self.sim.curr_path_length
        if success and self._first_success_step is None:
            self._first_success_step = steps
        terminated = (
            self.config.terminate_on_success
            and self._first_success_step is not None
            and steps - self._first_success_step >= self.config.steps_after_success
        )
        truncated = steps >= self.config.max_steps and not terminated
        out = self._observation(success)
        out["reward"] = torch.tensor([reward], dtype=torch.float32, device=self.device)
        out["terminated"] = torch.tensor([terminated], device=self.device)
        out["truncated"] = torch.tensor([truncated], device=self.device)
        out["done"] = torch.tensor([terminated or truncated], device=self.device)
        return out

    def close(self, *, raise_if_closed: bool = True):
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
        return super().close(raise_if_closed=raise_if_closed)


def make_env(
    task: str,
    config: MetaWorldConfig | None = None,
    *,
    seed: int | None = None,
    device: torch.device | str | None = None,
    **overrides,
) -> MetaWorldEnv:
    """Build the TorchRL environment of one Meta-World v3 task.

    See :class:`MetaWorldEnv` for the keys, and :class:`MetaWorldConfig` for the options
    (``image_size``, ``camera``, ``render``, ``max_steps``, ``terminate_on_success``,
    ``steps_after_success``, ``return_sim_state``), which may be given as keywords.
    """
    return MetaWorldEnv(task, config, seed=seed, device=device, **overrides)
