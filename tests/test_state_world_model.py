"""The learned state world model (an MLP ensemble) and its trainer."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env
from vlar_torchrl.trainers.collect import CollectConfig, collect
from vlar_torchrl.trainers.world_model import TrainWorldModelConfig, train_world_model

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
    cfg = TrainWorldModelConfig(data=(demos,), out=tmp_path / "wm", steps=400)
    info = train_world_model(cfg, progress=False)
    assert info["val_mse_1"] < info["val_mse_1_copy_last"]
    assert info["val_mse_5"] < info["val_mse_5_copy_last"]
    model = StateEnsembleWorldModel.from_pretrained(tmp_path / "wm")
    again = train_world_model(
        TrainWorldModelConfig(data=(demos,), out=tmp_path / "wm2", steps=400), progress=False
    )
    assert again["val_mse_1"] == info["val_mse_1"]  # seeded
    td = TensorDict(
        {("observation", "state"): torch.zeros(3, 8, 39), "action": torch.zeros(3, 8, 4)},
        [3, 8],
    )
    out = model.step(td)["next"]
    assert out["observation", "state"].shape == (3, 8, 39)
    assert out["observation", "state_std"].shape == (3, 8, 39)
    with pytest.raises(FileExistsError):
        train_world_model(cfg, progress=False)


def test_chunked_model_and_bad_input(demos, tmp_path):
    cfg = TrainWorldModelConfig(
        data=(demos,), out=tmp_path / "c", steps=100, model=StateEnsembleConfig(chunk_size=3)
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
