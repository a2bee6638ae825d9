"""The value against the base's own rollouts: outcome labels, the outcome AUROC report, and
the progress trainer with rollouts."""

from __future__ import annotations

import json

import pytest
import torch
from rollouts import drifting_rollouts
from vlar_torchrl.envs import MetaWorldConfig
from vlar_torchrl.trainers.collect import CollectConfig, collect
from vlar_torchrl.trainers.run_dir import held_out_episodes
from vlar_torchrl.trainers.value import TrainValueConfig, outcome_aurocs, train_value

from vlar_torchrl.data import read_columns
from vlar_torchrl.values import ProgressValue, outcome_labels, progress_labels
from vlar_torchrl.values.outcome_labels import state_rewards


def test_outcome_labels_on_a_hand_made_episode_table():
    # episode 7: 5 frames, first success at step 3 (next.success of frames 3 and 4);
    # episode 2: 5 frames, never succeeds
    success = torch.tensor([0, 0, 0, 1, 1, 0, 0, 0, 0, 0], dtype=torch.bool)
    episode = torch.tensor([7] * 5 + [2] * 5)
    g = 0.9
    labels = outcome_labels(success.reshape(-1, 1), episode, gamma=g)
    expected = torch.tensor([g**3, g**2, g, 1.0, 1.0, 0, 0, 0, 0, 0], dtype=torch.float32)
    assert labels.dtype == torch.float32 and torch.equal(labels, expected)
    assert torch.equal(outcome_labels(success, episode, gamma=1.0)[:5], torch.ones(5))
    # a success that is lost again later still counts from its first frame
    again = outcome_labels(torch.tensor([0, 1, 0], dtype=torch.bool), torch.zeros(3), 0.5)
    assert again.tolist() == [0.5, 1.0, 1.0]
    with pytest.raises(ValueError, match="gamma"):
        outcome_labels(success, episode, gamma=0.0)
    with pytest.raises(ValueError, match="contiguous"):
        outcome_labels(success, torch.tensor([0, 1] * 5))
    with pytest.raises(ValueError, match="rows"):
        outcome_labels(success, episode[:4])


def test_state_rewards_label_each_state_with_the_reward_that_reached_it():
    # next.reward of frame t is the reward of frame t + 1's state
    reward = torch.tensor([2.0, 4.0, 9.0, 30.0, 1.0, 5.0])
    episode = torch.tensor([3, 3, 3, 3, 8, 8])
    got = state_rewards(reward.reshape(-1, 1), episode, reward_scale=10.0)
    expected = torch.tensor([0.2, 0.2, 0.4, 0.9, 0.1, 0.1])  # 30 / 10 would be 3: clamped
    torch.testing.assert_close(got, expected)
    assert state_rewards(torch.tensor([50.0]), torch.tensor([0])).tolist() == [1.0]
    with pytest.raises(ValueError, match="reward_scale"):
        state_rewards(reward, episode, reward_scale=0.0)
    with pytest.raises(ValueError, match="rows"):
        state_rewards(reward, episode[:3])


def test_auroc_at_fractions_reads_the_right_frames():
    class Identity(ProgressValue):  # logit = the state itself: the score is its sigmoid
        def logits(self, obs):
            return obs.float()

    from vlar_torchrl.values import ProgressValueConfig

    value = Identity(ProgressValueConfig(state_dim=1))
    # 3 episodes of 4 frames; frame floor(f * 4): 0%, 25%, 50%, 75% -> frames 0, 1, 2, 3
    frames = torch.tensor(
        [[1.0], [0.0], [1.0], [1.0], [0.0], [1.0], [0.0], [1.0], [0.0], [0.0], [0.0], [0.0]]
    )
    episode = torch.tensor([0] * 4 + [1] * 4 + [2] * 4)
    success = torch.zeros(12)
    success[3] = success[7] = 1  # episodes 0 and 1 succeed
    report = outcome_aurocs(value, frames, episode, success)
    assert report["auroc_at"] == {"0%": 0.75, "25%": 0.75, "50%": 0.75, "75%": 1.0}
    assert report["auroc"] == 1.0 and report["episodes"] == 3 and report["successes"] == 2


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("outcome")
    env = MetaWorldConfig(render=False, max_steps=150, steps_after_success=3)
    collect(
        CollectConfig(suite="reach", episodes_per_task=3, out=root / "demos", num_envs=3, env=env),
        progress=False,
    )
    drifting_rollouts(root / "rollouts")
    return root


def _old_train_value(cfg: TrainValueConfig) -> ProgressValue:
    """The progress trainer before the outcome target (its seeds, split, loss and loop)."""
    cols = read_columns(cfg.data, ["observation.state"])
    frames, episode = cols["observation.state"], cols["episode_index"]
    index, label = progress_labels(frames, episode, 0.002)
    x, y, ep = frames[index], label, episode[index]
    held = held_out_episodes(ep, cfg.val_fraction, torch.Generator().manual_seed(cfg.seed))
    val = torch.isin(ep, held)
    x_train, y_train = x[~val], y[~val]
    torch.manual_seed(cfg.seed)
    model = ProgressValue(cfg.value)
    optim = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    g = torch.Generator().manual_seed(cfg.seed + 1)
    model.train()
    for _ in range(cfg.steps):
        batch = torch.randint(0, x_train.shape[0], (cfg.batch_size,), generator=g)
        pred = torch.sigmoid(model.logits(x_train[batch])).squeeze(-1)
        loss = torch.nn.functional.mse_loss(pred, y_train[batch])
        optim.zero_grad()
        loss.backward()
        optim.step()
    return model.eval()


def test_progress_training_is_unchanged(datasets, tmp_path):
    cfg = TrainValueConfig(data=datasets / "demos", out=tmp_path / "v", steps=40, batch_size=32)
    info = train_value(cfg, progress=False)
    new = ProgressValue.from_pretrained(tmp_path / "v").state_dict()
    old = _old_train_value(cfg).state_dict()
    assert all(torch.equal(new[k], old[k]) for k in old)
    saved = json.loads((tmp_path / "v" / "train_value_config.json").read_text())
    assert "target" not in saved and "gamma" not in saved  # the options file of before
    assert "rollouts" not in info and info["min_change"] == 0.002


def test_rollouts_with_other_features_are_refused_before_anything_is_written(datasets, tmp_path):
    """Rollouts whose state is another feature than the demonstrations' (here LeRobot's
    4-D agent_pos convention) are refused, naming both shapes, and leave nothing that
    blocks the corrected run."""
    other = tmp_path / "agent-pos"
    drifting_rollouts(other, episodes_per_task=1, num_envs=1, seed=0, agent_pos=True, max_steps=20)
    cfg = TrainValueConfig(data=datasets / "demos", rollouts=(other,), out=tmp_path / "v", steps=5)
    with pytest.raises(ValueError, match=r"different shapes \[\(4,\), \(39,\)\]"):
        train_value(cfg, progress=False)
    assert not (tmp_path / "v").exists()
    # what the failed start left (its options, no checkpoint) does not block the correction
    fixed = TrainValueConfig(
        data=datasets / "demos",
        rollouts=(datasets / "rollouts",),
        out=tmp_path / "v",
        steps=5,
    )
    train_value(fixed, progress=False)
    assert (tmp_path / "v" / "model.safetensors").is_file()


def test_normalize_state_standardises_by_the_training_frames_and_saves_it(datasets, tmp_path):
    from vlar_torchrl.values import ProgressValueConfig

    cfg = TrainValueConfig(
        data=datasets / "demos",
        value=ProgressValueConfig(normalize_state=True),
        out=tmp_path / "n",
        steps=20,
    )
    train_value(cfg, progress=False)
    value = ProgressValue.from_pretrained(tmp_path / "n")
    frames = read_columns(datasets / "demos", ["observation.state"])["observation.state"]
    # the shift is the training frames' mean: within the range of all frames, not zero
    assert value.config.normalize_state and value.state_shift.abs().sum() > 0
    assert (value.state_shift >= frames.min(0).values - 1e-6).all()
    assert (value.state_scale >= 1e-3).all()
    x = frames[:5]
    manual = value.head((x - value.state_shift) / value.state_scale)
    torch.testing.assert_close(value.logits(x), manual)
    with pytest.raises(ValueError, match="normalize_state"):
        ProgressValueConfig(input="image", normalize_state=True).validate()
    with pytest.raises(ValueError, match="without normalize_state"):
        ProgressValue().set_state_normalization(frames)
