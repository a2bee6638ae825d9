"""The Meta-World tasks as Gymnasium envs: ``gymnasium.make("vlar/<task>-v3")``, seeded
resets, steps equal to the TorchRL env's, Gymnasium's own env checker."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
import vlar_torchrl.envs  # noqa: F401 - registers vlar/<task>-v3
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from vlar_torchrl.envs import all_tasks, gym_id, make_env
from vlar_torchrl.envs.gym_env import GYM_TASKS, MetaWorldGymEnv


def _actions(n, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 4)).astype(np.float32)


def test_every_meta_world_task_is_registered():
    assert GYM_TASKS == all_tasks()  # the written-out list is Meta-World's
    assert all(gym_id(task) in gym.registry for task in all_tasks())
    assert gym_id("reach") == gym_id("reach-v3") == "vlar/reach-v3"
    assert gym.spec("vlar/reach-v3").max_episode_steps == 500


def test_make_reset_seed_and_step_are_deterministic_and_the_torchrl_envs():
    env = gym.make("vlar/push-v3", max_steps=20)
    assert isinstance(env.unwrapped, MetaWorldGymEnv)
    assert env.observation_space["state"].shape == (39,) and env.action_space.shape == (4,)

    def run(seed):
        obs, info = env.reset(seed=seed)
        states, rewards = [obs["state"]], []
        for action in _actions(5):
            obs, reward, terminated, truncated, info = env.step(action)
            states.append(obs["state"])
            rewards.append(reward)
            assert not terminated and not truncated
        return np.stack(states), rewards, info

    first, rewards, info = run(3)
    again, rewards_again, _ = run(3)
    assert np.array_equal(first, again) and rewards == rewards_again
    assert not np.array_equal(run(4)[0][0], first[0])  # another seed, another layout
    assert info["step_count"] == 5 and info["language_instruction"] == "Push the puck to a goal"
    # the layout of an episode seed, as vlar eval runs it: the same states as the TorchRL env
    obs, info = env.reset(options={"episode_seed": 7})
    real = make_env("push", render=False)
    td = real.reset(TensorDict({"episode_seed": torch.tensor([7])}, []))
    assert info["episode_seed"] == 7
    assert np.array_equal(obs["state"], td["observation", "state"].numpy())
    for action in _actions(3, seed=1):
        obs, reward, *_ = env.step(action)
        td = real.step(td.set("action", torch.from_numpy(action)))["next"]
        assert np.array_equal(obs["state"], td["observation", "state"].numpy())
        assert reward == pytest.approx(float(td["reward"]))
    # truncation at max_steps
    env.reset(seed=0)
    for action in _actions(20):
        *_, truncated, _ = env.step(action)
    assert truncated
    env.close()


def test_gymnasiums_env_checker_passes_with_and_without_pixels():
    with warnings.catch_warnings():
        # Meta-World's own state bounds are infinite: the checker only warns about that
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(gym.make("vlar/reach-v3").unwrapped)
        pixels = gym.make(
            "vlar/drawer-close-v3", obs_type="pixels_state", render_mode="rgb_array", image_size=32
        )
        check_env(pixels.unwrapped)
    obs, _ = pixels.reset(seed=0)
    assert obs["pixels"].shape == (32, 32, 3) and obs["pixels"].dtype == np.uint8
    assert np.array_equal(pixels.render(), obs["pixels"])
    # the module:id form imports the registering module first
    assert gym.make("vlar_torchrl.envs:vlar/reach-v3").reset(seed=0)[0]["state"].shape == (39,)


def test_misuse_is_named():
    with pytest.raises(ValueError, match="obs_type"):
        gym.make("vlar/reach-v3", obs_type="pixels")
    env = MetaWorldGymEnv("reach")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(4, dtype=np.float32))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(4, np.nan, dtype=np.float32))
