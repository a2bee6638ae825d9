"""The learned state world model (an MLP ensemble) and its trainer."""

from __future__ import annotations

import pytest
import torch
from interrupted_training import interrupted_after
from tensordict import NonTensorStack, TensorDict
from torchrl.envs.utils import check_env_specs
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env
from vlar_torchrl.trainers.collect import CollectConfig, collect
from vlar_torchrl.trainers.world_model import (
    TrainWorldModelConfig,
    _labelled_steps,
    train_world_model,
)

from vlar_torchrl.policies import ScriptedExpert
from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.reasoner import ReasonerConfig, VLAReasoner
from vlar_torchrl.search import MCTSConfig
from vlar_torchrl.values import ProgressValue, ProgressValueConfig
from vlar_torchrl.world_models import StateEnsembleConfig, StateEnsembleWorldModel


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("wm") / "demos"
    env = MetaWorldConfig(render=False, max_steps=200, steps_after_success=3)
    cfg = CollectConfig(suite="reach,push", episodes_per_task=5, out=out, num_envs=5, env=env)
    collect(cfg, progress=False)
    return out


def test_trained_model_beats_copying_the_last_state(demos, tmp_path):
    cfg = TrainWorldModelConfig(data=(demos,), out=tmp_path / "wm", steps=400, per_task=False)
    info = train_world_model(cfg, progress=False)
    assert info["val_mse_1"] < info["val_mse_1_copy_last"]
    assert info["val_mse_5"] < info["val_mse_5_copy_last"]
    model = StateEnsembleWorldModel.from_pretrained(tmp_path / "wm")
    again = train_world_model(
        TrainWorldModelConfig(data=(demos,), out=tmp_path / "wm2", steps=400, per_task=False),
        progress=False,
    )
    assert again["val_mse_1"] == info["val_mse_1"]  # seeded
    td = TensorDict(
        {("observation", "state"): torch.zeros(3, 8, 39), "action": torch.zeros(3, 8, 4)},
        [3, 8],
    )
    out = model.step(td)["next"]
    assert out["observation", "state"].shape == (3, 8, 39)
    assert out["observation", "state_std"].shape == (3, 8, 39)
    # the success probability, and its threshold
    p = out["success_probability"]
    assert p.shape == (3, 8, 1) and torch.equal(p, out["reward"])
    assert torch.equal(out["success"], p >= model.config.success_threshold)
    with pytest.raises(FileExistsError):
        train_world_model(cfg, progress=False)
    # the success head also learns from each episode's last step (no next state there):
    # one more success label than transitions per training episode
    train_episodes = 10 - info["val_episodes"]
    assert info["train_success_labels"] == info["train_transitions"] + train_episodes
    assert info["train_successes"] >= train_episodes


def test_labelled_steps_keep_the_last_step_of_each_episode():
    episode = torch.tensor([0, 0, 0, 1, 1, 2])
    t, has_next = _labelled_steps(episode, 1)
    assert t.tolist() == [0, 1, 2, 3, 4, 5]
    assert has_next.tolist() == [True, True, False, True, False, False]
    # a chunk of 2 actions: t and t + 1 in one episode; the next state t + 2 as well
    t, has_next = _labelled_steps(episode, 2)
    assert t.tolist() == [0, 1, 3]
    assert has_next.tolist() == [True, False, False]


def test_min_success_rule_takes_the_least_confident_member():
    torch.manual_seed(0)
    mean = StateEnsembleWorldModel(StateEnsembleConfig(state_dim=5, action_dim=2))
    least = StateEnsembleWorldModel(
        StateEnsembleConfig(state_dim=5, action_dim=2, success_rule="min")
    )
    least.ensemble.load_state_dict(mean.ensemble.state_dict())
    state, action = torch.randn(64, 5), torch.randn(64, 2)
    _, _, p_mean = mean.ensemble(state, action)
    _, _, p_min = least.ensemble(state, action)
    logits = mean.ensemble.members_forward(state, action)[1]
    assert torch.allclose(p_min, torch.sigmoid(logits).amin(0))
    assert bool((p_min <= p_mean + 1e-7).all()) and bool((p_min < p_mean - 1e-4).any())
    with pytest.raises(ValueError, match="success_rule"):
        StateEnsembleConfig(success_rule="max").validate()


def test_chunked_model_and_bad_input(demos, tmp_path):
    cfg = TrainWorldModelConfig(
        data=(demos,),
        out=tmp_path / "c",
        steps=100,
        model=StateEnsembleConfig(chunk_size=3),
        per_task=False,
    )
    info = train_world_model(cfg, progress=False)
    model = StateEnsembleWorldModel.from_pretrained(info["out"])
    assert model.action_spec.shape == (3, 4)
    td = TensorDict(
        {("observation", "state"): torch.zeros(2, 39), "action": torch.zeros(2, 4)}, [2]
    )
    with pytest.raises(ValueError, match="action"):
        model.step(td)
    bad = TrainWorldModelConfig(
        data=(demos,), out=tmp_path / "b", model=StateEnsembleConfig(state_dim=10)
    )
    with pytest.raises(ValueError, match="state-dim"):
        train_world_model(bad, progress=False)


def _instructions(*names):
    return NonTensorStack(*names)


def test_task_conditioned_model_reads_the_instruction(demos, tmp_path):
    info = train_world_model(
        TrainWorldModelConfig(data=(demos,), out=tmp_path / "task", steps=200), progress=False
    )
    assert info["val_mse_1"] < info["val_mse_1_copy_last"]
    model = StateEnsembleWorldModel.from_pretrained(info["out"])
    tasks = model.config.tasks
    assert len(tasks) == 2 and all(isinstance(t, str) for t in tasks)  # reach and push
    state = torch.randn(3, 39) * 0.1 + torch.tensor([0.0, 0.6, 0.2] * 13)
    td = TensorDict({("observation", "state"): state, "action": torch.rand(3, 4) * 2 - 1}, [3])
    with pytest.raises(KeyError, match="language_instruction"):
        model.step(td.clone())
    with pytest.raises(KeyError, match="language_instruction"):
        model.reset(td.select(("observation", "state")))
    first, second = td.clone(), td.clone()
    first["language_instruction"] = _instructions(tasks[0], tasks[0], tasks[1])
    second["language_instruction"] = _instructions(tasks[1], tasks[0], tasks[1])
    a, b = model.step(first)["next"], model.step(second)["next"]
    # the one-hot is an input: the row whose task changed predicts another next state
    diff = (a["observation", "state"] - b["observation", "state"]).abs().sum(-1)
    assert diff[0] > 0 and diff[1:].eq(0).all()
    assert list(a["language_instruction"]) == [tasks[0], tasks[0], tasks[1]]
    bad = td.clone()
    bad["language_instruction"] = _instructions(tasks[0], "Fly to the moon", tasks[1])
    with pytest.raises(ValueError, match="Fly to the moon"):
        model.step(bad)
    # reset passes the instruction through, and TorchRL's own checks and rollouts run
    roots = first.select(("observation", "state"), "language_instruction")
    assert list(model.reset(roots)["language_instruction"]) == list(first["language_instruction"])
    model.set_initial_states(roots)
    check_env_specs(model)
    assert model.rollout(3).batch_size == (3,)
    # the same trained as task-blind reads no instruction
    blind = train_world_model(
        TrainWorldModelConfig(data=(demos,), out=tmp_path / "blind", steps=50, per_task=False),
        progress=False,
    )
    blind = StateEnsembleWorldModel.from_pretrained(blind["out"])
    assert blind.config.tasks is None
    assert model.ensemble.config.input_dim == blind.ensemble.config.input_dim + 2
    # given tasks must hold the data's
    with pytest.raises(ValueError, match="model.tasks"):
        train_world_model(
            TrainWorldModelConfig(
                data=(demos,), out=tmp_path / "few", model=StateEnsembleConfig(tasks=(tasks[0],))
            ),
            progress=False,
        )
    assert not (tmp_path / "few").exists()
    with pytest.raises(ValueError, match="distinct"):
        StateEnsembleConfig(tasks=("a", "a")).validate()


def test_reasoner_runs_on_learned_world_model_and_value(demos, tmp_path):
    cfg = TrainWorldModelConfig(data=(demos,), out=tmp_path / "wm", steps=300)
    model = StateEnsembleWorldModel.from_pretrained(train_world_model(cfg, progress=False)["out"])
    value = ProgressValue(ProgressValueConfig(input="state"))
    reasoner = VLAReasoner(
        ScriptedExpert("reach"),
        KDEPrior(torch.rand(200, 4) * 2 - 1),
        model,
        value,
        ReasonerConfig(search=MCTSConfig(num_samples=32, num_children=4, max_depth=2)),
    )
    env = make_batched_env("reach", 2, MetaWorldConfig(render=False, max_steps=10))
    td = env.rollout(4, reasoner, break_when_any_done=False)
    # the root state was built by the model's reset (it has no state_std in the env)
    assert td["reasoner", "search", "expansions"].ge(1).all()
    assert not td["reasoner", "search", "fallback"].any()
    assert torch.isfinite(td["action"]).all()


def test_an_interrupted_run_resumes_to_the_same_weights(demos, tmp_path):
    from safetensors.torch import load_file

    def cfg(out):
        return TrainWorldModelConfig(
            data=(demos,), out=tmp_path / out, steps=60, checkpoint_every=20, per_task=False
        )

    train_world_model(cfg("whole"), progress=False)
    with interrupted_after(47):  # after the checkpoint at step 40
        train_world_model(cfg("cut"), progress=False)
    train_world_model(cfg("cut"), progress=False)
    whole = load_file(str(tmp_path / "whole" / "model.safetensors"))
    cut = load_file(str(tmp_path / "cut" / "model.safetensors"))
    assert all(torch.equal(whole[k], cut[k]) for k in whole)


def test_a_model_saved_with_a_removed_option_loads_at_its_kept_value_only(tmp_path):
    import json

    model = StateEnsembleWorldModel(StateEnsembleConfig(state_dim=6, action_dim=1, hidden=8))
    model.save_pretrained(tmp_path / "wm")
    meta = json.loads((tmp_path / "wm" / "config.json").read_text())
    # as a model saved before the separate head and the history were removed holds them
    meta["config"].update(success_head="shared", relative_positions=[], history=0)
    meta["config"].update(linear_skip=False)
    (tmp_path / "wm" / "config.json").write_text(json.dumps(meta))
    loaded = StateEnsembleWorldModel.from_pretrained(tmp_path / "wm")
    assert loaded.config == model.config
    meta["config"]["success_head"] = "separate"
    (tmp_path / "wm" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="success_head='separate', an option that was removed"):
        StateEnsembleWorldModel.from_pretrained(tmp_path / "wm")
    meta["config"].update(success_head="shared", history=2)  # the removed history model
    (tmp_path / "wm" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="history=2, an option that was removed"):
        StateEnsembleWorldModel.from_pretrained(tmp_path / "wm")
