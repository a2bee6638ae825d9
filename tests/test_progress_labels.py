"""Progress labels of sec. 3.4: keyframes with visible change, labelled t / (T - 1)."""

from __future__ import annotations

import pytest
import torch
from vlar_torchrl.envs import make_env

from vlar_torchrl.policies import ScriptedExpert
from vlar_torchrl.values.progress_labels import (
    dense_progress_labels,
    frame_change,
    keyframes,
    progress_labels,
)


def test_the_papers_example_ten_frames():
    frames = torch.arange(10.0)[:, None]  # every frame changes by 1
    index, label = progress_labels(frames, torch.zeros(10, dtype=torch.long), 0.5)
    assert index.tolist() == list(range(10))
    assert label[5].item() == pytest.approx(5 / 9)
    assert label[0].item() == 0.0 and label[-1].item() == 1.0


def test_episodes_are_labelled_separately():
    frames = torch.tensor([[0.0], [1.0], [2.0], [5.0], [5.0], [9.0]])
    episodes = torch.tensor([3, 3, 3, 7, 7, 7])
    index, label = progress_labels(frames, episodes, 0.5)
    assert index.tolist() == [0, 1, 2, 3, 5]  # frame 4 repeats frame 3
    assert label.tolist() == pytest.approx([0.0, 0.5, 1.0, 0.0, 1.0])
    one = progress_labels(torch.zeros(1, 2), torch.zeros(1, dtype=torch.long), 0.1)
    assert one[1].tolist() == [1.0]


def test_keyframes_of_a_real_demonstration_image_sequence():
    env = make_env("reach", image_size=32, terminate_on_success=True, steps_after_success=5)
    td = env.rollout(200, ScriptedExpert("reach"))
    images = td["observation", "image"]
    kept = keyframes(images, min_change=0.01)
    assert kept[0] == 0 and kept[-1] == images.shape[0] - 1
    assert 2 <= kept.numel() < images.shape[0]  # dense frames were dropped
    changes = frame_change(images[kept[1:-1]], images[kept[:-2]])
    assert (changes >= 0.01).all()  # visible change between consecutive kept frames
    assert frame_change(images[:1], images[:1]).item() == 0.0


def test_bad_input():
    with pytest.raises(ValueError, match="without frames"):
        keyframes(torch.zeros(0, 3), 0.1)
    with pytest.raises(ValueError, match="NaN"):
        keyframes(torch.tensor([[0.0], [float("nan")]]), 0.1)
    with pytest.raises(ValueError, match="contiguous"):
        progress_labels(torch.zeros(3, 1), torch.tensor([0, 1, 0]), 0.1)
    with pytest.raises(ValueError, match="rows"):
        progress_labels(torch.zeros(3, 1), torch.tensor([0, 0]), 0.1)
    with pytest.raises(ValueError, match="min_change"):
        keyframes(torch.zeros(2, 1), -1.0)


def test_dense_labels_interpolate_between_keyframes_per_episode():
    states = torch.tensor([[0.0], [0.001], [0.1], [0.1005], [0.3], [0.3002], [0.5], [0.5], [0.9]])
    episode = torch.tensor([0, 0, 0, 0, 0, 0, 1, 1, 2])
    index, label = progress_labels(states, episode, 0.05)
    dense = dense_progress_labels(states, episode, 0.05)
    assert torch.equal(dense[index], label)  # the keyframes keep their labels
    first = dense[:6]
    assert first[0] == 0 and first[-1] == 1 and bool((first.diff() > 0).all())
    assert torch.allclose(first[1], torch.tensor(0.25))  # halfway between keyframes 0 and 2
    assert dense[6:8].tolist() == [0.0, 1.0] and dense[8] == 1.0  # a one-frame episode: 1
