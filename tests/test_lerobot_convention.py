"""LeRobot's Meta-World convention: frames and state as LeRobot's env gives them, a
dataset in its layout, a policy trained here scored by LeRobot's own evaluation, and a
LeRobot-convention policy as the reasoner's base."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import torch
from vlar_torchrl.envs import MetaWorldConfig, make_env
from vlar_torchrl.envs.rendering import SceneRenderer
from vlar_torchrl.trainers.collect import FULL_STATE, CollectConfig, collect
from vlar_torchrl.trainers.lerobot_policy import TrainLeRobotConfig, train_lerobot

from vlar_torchrl.evaluation import EvalConfig, evaluate
from vlar_torchrl.prior import KDEPrior

SIZE = 32


def test_full_quality_frames_equal_lerobot_metaworld_env():
    """Our renderer at LeRobot's settings (corner4, full quality, 480 px) gives the frames
    of LeRobot's MetaworldEnv (its corner2 moved to corner4's pose, flipped) exactly."""
    from lerobot.envs.metaworld import MetaworldEnv

    theirs = MetaworldEnv("reach-v3", obs_type="pixels_agent_pos")
    obs, _ = theirs.reset(seed=3)
    for _ in range(3):
        obs, *_ = theirs.step(np.full(4, 0.5, dtype=np.float32))
    ours = SceneRenderer(theirs._env.model, 480, "corner4", quality="full")
    frame = ours.render(theirs._env.data)
    assert frame.shape == (3, 480, 480)
    assert np.array_equal(frame, obs["pixels"].transpose(2, 0, 1))
    fast = SceneRenderer(theirs._env.model, 480, "corner4")  # fast: another look
    assert not np.array_equal(fast.render(theirs._env.data), frame)
    ours.close(), fast.close(), theirs.close()


def test_lerobot_convention_env():
    cfg = MetaWorldConfig.lerobot(image_size=SIZE)
    assert (cfg.camera, cfg.render_quality, cfg.agent_pos) == ("corner4", "full", True)
    assert MetaWorldConfig.lerobot().image_size == 480
    env = make_env("reach", cfg)
    td = env.rollout(3, break_when_any_done=False)
    assert td["observation", "agent_pos"].shape == (3, 4)
    assert torch.equal(td["observation", "agent_pos"], td["observation", "state"][:, :4])
    assert env.observation_spec["observation", "agent_pos"].shape == (4,)
    assert td["observation", "image"].shape == (3, 3, SIZE, SIZE)
    with pytest.raises(ValueError, match="unknown render quality 'best'"):
        make_env("reach", render_quality="best")
    with pytest.raises(ValueError, match="16 to 480"):
        make_env("reach", image_size=481)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A dataset in LeRobot's convention and a tiny ACT trained on it by LeRobot's
    trainer, with LeRobot's resize step in its preprocessor."""
    root = tmp_path_factory.mktemp("convention")
    env = MetaWorldConfig.lerobot(image_size=SIZE, max_steps=150, steps_after_success=3)
    collect(
        CollectConfig(suite="reach", episodes_per_task=2, out=root / "demos", num_envs=2, env=env),
        progress=False,
    )
    cfg = TrainLeRobotConfig(
        policy="act", data=root / "demos", out=root / "act", steps=6, checkpoint_every=6,
        log_every=3, width=32, layers=1, chunk_size=8, n_action_steps=4, batch_size=4,
        resize_images=True,
    )  # fmt: skip
    train_lerobot(cfg, progress=False)
    return root


def test_dataset_in_lerobot_convention(trained):
    from vlar_torchrl.data import read_columns

    info = json.loads((trained / "demos" / "meta" / "info.json").read_text())
    assert info["features"]["observation.state"]["shape"] == [4]
    assert info["features"][FULL_STATE]["shape"] == [39]
    cols = read_columns(trained / "demos", ["observation.state", FULL_STATE])
    assert torch.equal(cols["observation.state"], cols[FULL_STATE][:, :4])
    # the trained policy reads the 4-D state, as LeRobot's Meta-World policies do
    config = json.loads((trained / "act" / "pretrained_model" / "config.json").read_text())
    assert config["input_features"]["observation.state"]["shape"] == [4]
    assert FULL_STATE not in config["input_features"]


def test_lerobot_eval_scores_a_policy_trained_here(trained, tmp_path, monkeypatch):
    """LeRobot's own evaluation (``lerobot-eval``'s ``eval_main``, its Meta-World env at
    480 px) runs the policy trained here; its episodes are cut to 12 steps for time."""
    from lerobot.envs import metaworld as lerobot_metaworld
    from lerobot.scripts import lerobot_eval

    from vlar_torchrl.policies.lerobot_resize import image_resize_of

    assert image_resize_of(trained / "act") == (SIZE, SIZE)
    make_task = lerobot_metaworld.MetaworldEnv._make_envs_task

    def short(self, name):
        env = make_task(self, name)
        env.max_path_length = 12
        return env

    monkeypatch.setattr(lerobot_metaworld.MetaworldEnv, "_make_envs_task", short)
    out = tmp_path / "lerobot-eval"
    argv = [
        "lerobot-eval", f"--policy.path={trained / 'act' / 'pretrained_model'}",
        "--env.type=metaworld", "--env.task=reach-v3", "--eval.n_episodes=1",
        "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={out}",
    ]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    lerobot_eval.eval_main()
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 1 and 0.0 <= overall["pc_success"] <= 100.0


def test_a_lerobot_convention_policy_is_the_reasoners_base(trained, tmp_path):
    prior = tmp_path / "prior"
    points = torch.rand(300, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    KDEPrior(points).save_pretrained(prior)
    options = {
        "base": "lerobot",
        "base_args": {"path": str(trained / "act"), "state_key": ["observation", "agent_pos"]},
        "prior": str(prior),
        "planner": "paper",
        "search": {"num_samples": 8, "num_children": 2, "max_depth": 1},
    }
    cfg = EvalConfig(
        policy="reasoner", policy_args=json.dumps(options), suite="reach", episodes=1,
        num_envs=1, log_images=False, out=tmp_path / "eval",
        env=MetaWorldConfig.lerobot(image_size=SIZE, max_steps=6),
    )  # fmt: skip
    result = evaluate(cfg, progress=False)
    assert result["overall"]["episodes"] == 1 and result["overall"]["errors"] == 0
    assert result["overall"]["searches"] == 6 and result["overall"]["fallbacks"] == 0
