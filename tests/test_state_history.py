"""The previous states and actions beside the state: the env's ``state_history``, the
state world model that reads and carries them, its training and its branches."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env, make_env
from vlar_torchrl.trainers.world_model import TrainWorldModelConfig, train_world_model

from vlar_torchrl.components import StateEnsembleWorldModelSpec
from vlar_torchrl.policies.registry import reasoner_env_requirements
from vlar_torchrl.world_models import StateEnsembleConfig, StateEnsembleWorldModel
from vlar_torchrl.world_models.state_history import HISTORY, episode_history, shift_history

S, A = 39, 4


def test_episode_history_is_the_previous_pairs_latest_first_padded_at_rest():
    state = torch.arange(10.0).reshape(5, 2)  # S = 2
    action = torch.tensor([[0.5], [3.0], [-0.25], [0.125], [-4.0]])  # A = 1
    episode = torch.tensor([0, 0, 0, 1, 1])
    frame = torch.tensor([0, 1, 2, 0, 1])
    history, complete = episode_history(state, action, episode, frame, 2)
    s0, s1, s3 = [0.0, 1.0], [2.0, 3.0], [6.0, 7.0]
    rest0, rest3 = s0 + [0.0], s3 + [0.0]
    assert history.tolist() == [
        rest0 + rest0,
        s0 + [0.5] + rest0,
        s1 + [1.0] + s0 + [0.5],  # the action as executed: clipped to [-1, 1]
        rest3 + rest3,  # a new episode starts at rest again
        s3 + [0.125] + rest3,
    ]
    assert complete.tolist() == [False, False, True, False, False]
    # the model's own step: the pair stepped from first, the oldest dropped
    assert shift_history(history[2:3], state[2:3], action[2:3]).tolist() == [
        [4.0, 5.0, -0.25] + s1 + [1.0]
    ]
    with pytest.raises(ValueError, match="not contiguous"):
        episode_history(state, action, episode, torch.tensor([0, 2, 3, 0, 1]), 2)
    with pytest.raises(ValueError, match="whole number"):
        shift_history(torch.zeros(1, 5), state[:1], action[:1])


def test_env_history_holds_the_previous_states_and_executed_actions():
    env = make_env("reach", render=False, state_history=2, return_sim_state=True)
    check_env_specs(env)
    td = env.reset(TensorDict({"episode_seed": torch.tensor([4])}, []))
    h = td["observation", "history"]
    assert h.shape == (2 * (S + A),)
    assert torch.equal(h[:S], td["observation", "state"]) and not h[S : S + A].any()
    actions = torch.tensor([[2.0, -0.5, 0.3, 1.0], [0.2, 0.1, -3.0, 0.0], [0.0, 0.4, 0.0, -1.0]])
    states, histories = [td["observation", "state"]], []
    for a in actions:
        td = env.step(td.set("action", a))["next"]
        states.append(td["observation", "state"])
        histories.append(td["observation", "history"])
    clipped = actions.clamp(-1, 1)
    last = histories[-1]
    assert torch.equal(last[:S], states[2]) and torch.equal(last[S : S + A], clipped[2])
    assert torch.equal(last[S + A : 2 * S + A], states[1]) and torch.equal(last[-A:], clipped[1])
    # a restore keeps the history it is given; a reset by seed starts at rest again
    restored = env.reset(td.select("sim_state", ("observation", "history")))
    assert torch.equal(restored["observation", "history"], last)
    again = env.reset(TensorDict({"episode_seed": torch.tensor([4])}, []))
    assert torch.equal(again["observation", "history"], h)
    batched = make_batched_env("reach", 2, MetaWorldConfig(render=False, state_history=1))
    traj = batched.rollout(3)
    assert traj["next", "observation", "history"].shape == (2, 3, S + A)
    assert torch.equal(
        traj["next", "observation", "history"][:, 1, :S], traj["observation", "state"][:, 1]
    )
    with pytest.raises(ValueError, match="state_history must be >= 0"):
        make_env("reach", render=False, state_history=-1)


def test_world_model_reads_and_carries_the_history_and_names_the_env_option(tmp_path):
    torch.manual_seed(0)
    config = StateEnsembleConfig(hidden=16, history=2)
    model = StateEnsembleWorldModel(config)
    env = make_batched_env("reach", 2, MetaWorldConfig(render=False, state_history=2))
    root = env.reset()
    start = model.reset(root)
    assert torch.equal(start[HISTORY], root["observation", "history"])
    action = torch.rand(2, A) * 4 - 2
    out = model.step(start.set("action", action))["next"]
    expected = shift_history(root["observation", "history"], root["observation", "state"], action)
    assert torch.equal(out[HISTORY], expected)
    check_env_specs(
        StateEnsembleWorldModel(config, initial_states=root.select(*start.keys(True, True)))
    )
    # without the env's history, the error names the option that gives it
    bare = make_batched_env("reach", 2, MetaWorldConfig(render=False)).reset()
    with pytest.raises(KeyError, match="state_history=2"):
        model.reset(bare)
    # the network reads the history's states as the steps between them
    x = model.ensemble.inputs(
        root["observation", "state"], action, None, root["observation", "history"]
    )
    first = root["observation", "state"]
    assert torch.equal(x[:, S + A : 2 * S + A], first - first)  # at rest: no step yet
    later = out[HISTORY]
    x = model.ensemble.inputs(out["observation", "state"], action, None, later)
    steps = out["observation", "state"] - later[:, :S], later[:, :S] - later[:, S + A : 2 * S + A]
    assert torch.allclose(x[:, S + A : 2 * S + A], steps[0])
    assert torch.equal(x[:, 2 * S + A : 2 * S + 2 * A], later[:, S : S + A])
    assert torch.allclose(x[:, 2 * S + 2 * A : 3 * S + 2 * A], steps[1])
    with pytest.raises(ValueError, match="history \\[3, 86\\]"):
        model.ensemble(torch.zeros(3, S), torch.zeros(3, A), None, torch.zeros(3, 43))
    with pytest.raises(ValueError, match="chunk_size"):
        StateEnsembleConfig(history=1, chunk_size=4).validate()
    # the reasoner's env is asked for the history the folder's model reads
    model.save_pretrained(tmp_path / "wm")
    assert StateEnsembleWorldModelSpec(str(tmp_path / "wm")).env_requirements() == {
        "state_history": 2
    }
    StateEnsembleWorldModel(StateEnsembleConfig(hidden=16)).save_pretrained(tmp_path / "plain")
    assert StateEnsembleWorldModelSpec(str(tmp_path / "plain")).env_requirements() == {}
    # and so is the env of `vlar eval --policy reasoner`
    wanted = reasoner_env_requirements({"world_model": str(tmp_path / "wm")})
    assert wanted["state_history"] == 2 and wanted["return_sim_state"] is True
    assert "state_history" not in reasoner_env_requirements(
        {"world_model": str(tmp_path / "plain")}
    )


@pytest.fixture(scope="module")
def lagged_episodes(tmp_path_factory):
    """A LeRobot dataset of a point whose step is the action before last: ``s_{t+1} =
    s_t + 0.1 a_{t-1}`` under random actions (a target that leads the point, as
    Meta-World's mocap leads the hand). The state alone cannot say where it goes."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("history") / "lagged"
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    dataset = LeRobotDataset.create("vlar/lagged", 10, features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(20):
        state, previous = rng.uniform(-1, 1, 2).astype(np.float32), np.zeros(2, np.float32)
        for _ in range(40):
            action = rng.uniform(-1, 1, 2).astype(np.float32)
            dataset.add_frame(
                {
                    "observation.state": state.copy(),
                    "action": action,
                    "next.success": np.zeros(1, bool),
                    "task": "follow",
                }
            )
            state, previous = state + 0.1 * previous, action
        dataset.save_episode()
    dataset.finalize()
    return root


def test_a_model_with_history_predicts_what_the_state_hides(lagged_episodes, tmp_path):
    def run(history, linear_skip=False):
        model = StateEnsembleConfig(
            state_dim=2, action_dim=2, hidden=64, history=history, linear_skip=linear_skip
        )
        out = tmp_path / f"wm{history}{linear_skip}"
        cfg = TrainWorldModelConfig(
            data=(lagged_episodes,), out=out, steps=400, per_task=False, model=model
        )
        return train_world_model(cfg, progress=False)

    plain, with_history, linear = run(0), run(1), run(1, linear_skip=True)
    # the plain model can only guess the step's mean: its error is the step's variance
    assert plain["val_mse_1"] > 0.5 * plain["val_mse_1_copy_last"]
    assert with_history["val_mse_1"] < 0.1 * plain["val_mse_1"]
    assert with_history["val_mse_5"] < 0.2 * plain["val_mse_5"]
    assert linear["val_mse_1"] < 0.1 * plain["val_mse_1"]
    # the linear path adds to the MLP's delta: with the MLP's output zeroed, the delta
    # is the linear map of the normalised input
    ens = StateEnsembleWorldModel.from_pretrained(linear["out"]).ensemble
    with torch.no_grad():
        ens.out.weight.zero_()
        ens.out.bias.zero_()
        x = ens.inputs(torch.rand(3, 2), torch.rand(3, 2), None, torch.rand(3, 4))
        delta, _ = ens.member_outputs(x)
        z = (x - ens.input_mean) / ens.input_std
        expected = torch.einsum("ni,eio->eno", z, ens.linear.weight) + ens.linear.bias
    assert torch.allclose(delta, expected, atol=1e-6) and delta.abs().sum() > 0
    model = StateEnsembleWorldModel.from_pretrained(with_history["out"])
    assert model.config.history == 1
    with pytest.raises(ValueError, match="--unroll 1 with --model.history"):
        TrainWorldModelConfig(unroll=4, model=StateEnsembleConfig(history=2)).validate()
