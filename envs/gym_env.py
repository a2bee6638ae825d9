"""Meta-World tasks as plain Gymnasium envs: ``gymnasium.make("vlar/reach-v3")``.

TorchRL's ``register_gym`` cannot register :class:`~vlar_torchrl.envs.MetaWorldEnv` (its
``"language_instruction"`` is a ``NonTensor``, which no Gymnasium space holds), so each of
the 50 Meta-World v3 tasks is registered here as ``vlar/<task>-v3`` (Meta-World's own task
names, LeRobot's without its ``metaworld-`` prefix), a :class:`MetaWorldGymEnv` wrapping
the same MuJoCo env: the same layouts, physics, rewards and success. Importing
``vlar_torchrl.envs`` registers them; ``gymnasium.make("vlar_torchrl.envs:vlar/reach-v3")``
imports it first.

Examples:
    >>> import gymnasium as gym
    >>> import vlar_torchrl.envs  # registers vlar/<task>-v3
    >>> env = gym.make("vlar/reach-v3")
    >>> obs, info = env.reset(seed=0)
    >>> obs["state"].shape, info["language_instruction"]
    ((39,), 'Reach a goal position')
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    >>> sorted(info)
    ['episode_seed', 'is_success', 'language_instruction', 'step_count', 'success']
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict

from .metaworld_env import ACTION_DIM, MAX_EPISODE_STEPS, STATE_DIM, MetaWorldConfig, MetaWorldEnv

__all__ = ["GYM_NAMESPACE", "MetaWorldGymEnv", "gym_id", "register_gym_envs"]

GYM_NAMESPACE = "vlar"
#: Meta-World v3's 50 tasks (``metaworld.env_dict.ALL_V3_ENVIRONMENTS``, in its order),
#: written out so that registering them does not import Meta-World (a test compares them)
GYM_TASKS = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3",
    "button-press-topdown-v3", "button-press-topdown-wall-v3", "button-press-v3",
    "button-press-wall-v3", "coffee-button-v3", "coffee-pull-v3", "coffee-push-v3",
    "dial-turn-v3", "disassemble-v3", "door-close-v3", "door-lock-v3", "door-open-v3",
    "door-unlock-v3", "hand-insert-v3", "drawer-close-v3", "drawer-open-v3",
    "faucet-open-v3", "faucet-close-v3", "hammer-v3", "handle-press-side-v3",
    "handle-press-v3", "handle-pull-side-v3", "handle-pull-v3", "lever-pull-v3",
    "pick-place-wall-v3", "pick-out-of-hole-v3", "pick-place-v3", "plate-slide-v3",
    "plate-slide-side-v3", "plate-slide-back-v3", "plate-slide-back-side-v3",
    "peg-insert-side-v3", "peg-unplug-side-v3", "soccer-v3", "stick-push-v3",
    "stick-pull-v3", "push-v3", "push-wall-v3", "push-back-v3", "reach-v3",
    "reach-wall-v3", "shelf-place-v3", "sweep-into-v3", "sweep-v3", "window-open-v3",
    "window-close-v3",
)  # fmt: skip
_OBS_TYPES = ("state", "pixels_state")


class MetaWorldGymEnv(gym.Env):
    """One Meta-World v3 task as a Gymnasium env, wrapping :class:`MetaWorldEnv`.

    Observations are a ``Dict`` space: ``"state"`` float32 ``[39]`` and, with
    ``obs_type="pixels_state"``, ``"pixels"`` uint8 ``[H, W, 3]`` (LeRobot's layout of
    a camera frame). Actions are a ``Box`` float32 ``[4]`` in ``[-1, 1]``. ``info`` holds
    ``"language_instruction"``, ``"episode_seed"``, ``"step_count"``, ``"success"`` and
    ``"is_success"`` (LeRobot's name). ``terminated`` is set at success (see
    ``terminate_on_success``), ``truncated`` after ``max_steps``.

    ``reset(seed=s)`` seeds the env's generator, which draws the episode's layout seed;
    ``reset(options={"episode_seed": e})`` runs the layout of episode seed ``e``, the one
    ``vlar eval`` runs for episode ``e`` (seed 0).

    Args:
        task: a Meta-World v3 task (``reach-v3``, or ``reach``).
        render_mode: ``None`` or ``"rgb_array"`` (:meth:`render` returns the latest
            camera frame, ``[H, W, 3]`` uint8).
        obs_type: ``"state"`` or ``"pixels_state"``.
        image_size, camera, max_steps, terminate_on_success, steps_after_success: the
            :class:`MetaWorldConfig` options.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(
        self,
        task: str,
        render_mode: str | None = None,
        obs_type: str = "state",
        *,
        image_size: int = 64,
        camera: str = "corner4",
        max_steps: int = MAX_EPISODE_STEPS,
        terminate_on_success: bool = True,
        steps_after_success: int = 0,
    ):
        if obs_type not in _OBS_TYPES:
            raise ValueError(f"obs_type must be one of {_OBS_TYPES}, got {obs_type!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.obs_type = obs_type
        config = MetaWorldConfig(
            image_size=image_size,
            camera=camera,
            render=obs_type == "pixels_state" or render_mode == "rgb_array",
            max_steps=max_steps,
            terminate_on_success=terminate_on_success,
            steps_after_success=steps_after_success,
        )
        self._env = MetaWorldEnv(task, config)
        self.task = self._env.task
        self.task_description = self._env.instruction
        observation = {
            "state": spaces.Box(-np.inf, np.inf, shape=(STATE_DIM,), dtype=np.float32),
        }
        if obs_type == "pixels_state":
            frame = (image_size, image_size, 3)
            observation["pixels"] = spaces.Box(0, 255, shape=frame, dtype=np.uint8)
        self.observation_space = spaces.Dict(observation)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self._td: TensorDict | None = None

    def _observation(self, td: TensorDict) -> dict:
        obs = {"state": td.get(("observation", "state")).numpy().astype(np.float32)}
        if self.obs_type == "pixels_state":
            obs["pixels"] = self._frame(td)
        return obs

    @staticmethod
    def _frame(td: TensorDict) -> np.ndarray:
        return td.get(("observation", "image")).permute(1, 2, 0).contiguous().numpy()

    def _info(self, td: TensorDict) -> dict:
        success = bool(td.get("success").reshape(-1)[0])
        return {
            "language_instruction": self.task_description,
            "episode_seed": int(td.get("episode_seed").reshape(-1)[0]),
            "step_count": int(td.get("step_count").reshape(-1)[0]),
            "success": success,
            "is_success": success,
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "episode_seed" in options:
            episode_seed = int(options["episode_seed"])
        else:
            episode_seed = int(self.np_random.integers(0, 2**31 - 1))
        given = TensorDict({"episode_seed": torch.tensor([episode_seed])}, batch_size=[])
        self._td = self._env.reset(given)
        return self._observation(self._td), self._info(self._td)

    def step(self, action):
        if self._td is None:
            raise RuntimeError(f"{type(self).__name__}.step before reset: call reset() first")
        action = torch.as_tensor(np.asarray(action, dtype=np.float32).reshape(-1))
        td = self._env.step(self._td.set("action", action)).get("next")
        self._td = td
        reward = float(td.get("reward").reshape(-1)[0])
        terminated = bool(td.get("terminated").reshape(-1)[0])
        truncated = bool(td.get("truncated").reshape(-1)[0])
        return self._observation(td), reward, terminated, truncated, self._info(td)

    def render(self):
        if self.render_mode != "rgb_array" or self._td is None:
            return None
        return self._frame(self._td)

    def close(self):
        if not self._env.is_closed:
            self._env.close()


def gym_id(task: str) -> str:
    """The Gymnasium id of a Meta-World task (``reach`` or ``reach-v3``: ``vlar/reach-v3``)."""
    name = task if task.endswith("-v3") else f"{task}-v3"
    return f"{GYM_NAMESPACE}/{name}"


def register_gym_envs() -> list[str]:
    """Register ``vlar/<task>-v3`` for every Meta-World v3 task (once); their ids."""
    ids = []
    for task in GYM_TASKS:
        env_id = gym_id(task)
        if env_id not in gym.registry:
            gym.register(
                env_id,
                entry_point=f"{__name__}:MetaWorldGymEnv",
                kwargs={"task": task},
                max_episode_steps=MAX_EPISODE_STEPS,
            )
        ids.append(env_id)
    return ids
