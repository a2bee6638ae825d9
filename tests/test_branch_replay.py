"""The world model's own branches replayed in the simulator (vlar collect-branches), and
its success head fine-tuned on them (vlar train success-head)."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file
from tensordict import TensorDict
from vlar_torchrl.envs import make_env
from vlar_torchrl.trainers.branch_replay import (
    BranchRecorder,
    CollectBranchesConfig,
    collect_branches,
    load_branches,
    replay_in_simulator,
)
from vlar_torchrl.trainers.siblings import failed_states
from vlar_torchrl.trainers.success_head import (
    TrainSuccessHeadConfig,
    head_metrics,
    train_success_head,
)

from vlar_torchrl.components import ReasonerPolicyArgs, SimulatorWorldModelSpec
from vlar_torchrl.policies import ScriptedExpert
from vlar_torchrl.values import ProgressValue
from vlar_torchrl.world_models import StateEnsembleConfig, StateEnsembleWorldModel


def test_replay_marks_the_step_the_real_branch_succeeds_and_keeps_it():
    env = make_env("reach", render=False, return_sim_state=True, max_steps=200)
    expert = ScriptedExpert("reach")
    td = env.reset(TensorDict({"episode_seed": torch.tensor([3])}, batch_size=[]))
    root, actions, success = td.get("sim_state").clone(), [], []
    for _ in range(60):
        td = expert(td)
        actions.append(td.get("action").clone())
        td = env.step(td)
        success.append(bool(td.get(("next", "success"))))
        td = env.step_mdp(td)
    first = success.index(True)  # the expert reaches the goal within 60 steps
    actions = torch.stack(actions)
    simulator = SimulatorWorldModelSpec().build("reach")
    # row 0: the expert's actions; row 1: standing still never succeeds
    rows = torch.stack([actions, torch.zeros_like(actions)])
    hit = replay_in_simulator(simulator, root.unsqueeze(0).expand(2, -1).clone(), rows)
    assert hit[0].tolist() == [t >= first for t in range(60)]
    assert not hit[1].any()
    with pytest.raises(ValueError, match="NaN"):
        replay_in_simulator(simulator, root[None], torch.full((1, 2, 4), float("nan")))


def _small(tmp_path, world_model, **kw) -> CollectBranchesConfig:
    args = {
        "value": str(tmp_path / "value"),
        "horizon": {"horizon": 2, "continuation": 2, "num_children": 3, "value_weight": 0.5},
    }
    base = dict(suite="reach", episodes_per_task=2, roots_per_task=4, roots_per_search=3)
    return CollectBranchesConfig(
        world_model=world_model, reasoner_args=json.dumps(args), max_steps=15, **{**base, **kw}
    )


def test_collect_branches_records_whole_branches_and_their_real_outcome(tmp_path):
    torch.manual_seed(0)
    ProgressValue().save_pretrained(tmp_path / "value")
    # an untrained model that says every step succeeds: without ends_on_success False
    # every branch would end after one step
    sure = StateEnsembleConfig(hidden=16, success_head="separate", success_threshold=0.01)
    StateEnsembleWorldModel(sure).save_pretrained(tmp_path / "wm")
    out = tmp_path / "branches"
    info = collect_branches(_small(tmp_path, tmp_path / "wm", out=out), progress=False)
    data, saved = load_branches(out)
    assert info["branches"] == 12 and info["steps"] == 4 and saved["tasks"] == ["reach-v3"]
    assert data["states"].shape == (12, 4, 39) and data["actions"].shape == (12, 4, 4)
    assert torch.isfinite(data["states"]).all() and torch.isfinite(data["actions"]).all()
    assert info["predicted_successes"] == 12 and (data["predicted"] > 0.01).all()
    # every child of a root starts from the root's real state; the children differ
    first = data["states"][:, 0].reshape(4, 3, 39)
    assert torch.equal(first, first[:, :1].expand(-1, 3, -1))
    assert not torch.equal(data["actions"][0::3, 0], data["actions"][2::3, 0])
    assert data["child"].tolist() == [0, 1, 2] * 4 and data["root"].tolist()[:4] == [0, 0, 0, 1]
    # what was recorded is what the model stepped: its next state is the next step's input
    ens = StateEnsembleWorldModel.from_pretrained(tmp_path / "wm").ensemble
    with torch.no_grad():
        nxt, _, p = ens(data["states"][:, 0], data["actions"][:, 0])
    assert torch.allclose(nxt, data["states"][:, 1], atol=1e-5)
    assert torch.allclose(p, data["predicted"][:, 0], atol=1e-6)
    # the labels are the simulator's: the same actions replayed from the exact root
    # (4 steps from a failed episode's state do not reach the goal)
    assert data["labels"].dtype == torch.bool and not data["labels"].any()
    assert info["real_successes"] == 0 and info["both"] == 0
    assert (data["model_task"] == -1).all()
    again = collect_branches(_small(tmp_path, tmp_path / "wm", out=tmp_path / "b2"), progress=False)
    assert again["branches"] == 12
    assert torch.equal(load_branches(tmp_path / "b2")[0]["actions"], data["actions"])
    with pytest.raises(FileExistsError, match="already exists"):
        collect_branches(_small(tmp_path, tmp_path / "wm", out=out), progress=False)


def test_roots_from_the_reasoner_are_states_its_own_search_reached():
    # the simulator and the oracle value: the reasoner's corrections move its episodes
    # away from the base's; every frame of two failed 15-step episodes is a root
    horizon = {"horizon": 2, "continuation": 2, "num_children": 3}
    spec = ReasonerPolicyArgs.from_dict({"horizon": horizon}).to_spec()
    frames = {}
    for acting in (None, spec):
        _, roots = failed_states("reach", 2, 30, 15, 5, spec, acting=acting)
        order = (
            roots.get("episode_seed").reshape(-1) * 100 + roots.get("step_count").reshape(-1)
        ).argsort()
        frames[acting is None] = roots[order]
    base, own = frames[True], frames[False]
    assert base.shape == own.shape == (30,)
    assert ("reasoner", "search", "chosen") not in base.keys(True, True)
    chosen = own.get(("reasoner", "search", "chosen"))
    assert bool((chosen > 0).any())  # the search replaced the base's action somewhere
    state = ("observation", "state")
    assert torch.equal(base.get(state)[[0, 15]], own.get(state)[[0, 15]])  # same layouts
    assert not torch.allclose(base.get(state), own.get(state))


def test_bad_collection_options_are_named(tmp_path):
    with pytest.raises(ValueError, match="roots_per_search"):
        _small(tmp_path, "wm", roots_per_search=0).validate()
    with pytest.raises(ValueError, match="must not set world_model"):
        CollectBranchesConfig(reasoner_args='{"world_model": "simulator"}').validate()
    with pytest.raises(ValueError, match="unknown task"):
        _small(tmp_path, "wm", suite="reach,flying").validate()
    with pytest.raises(ValueError, match="roots_from must be one of"):
        _small(tmp_path, "wm", roots_from="expert").validate()
    with pytest.raises(FileNotFoundError, match="not a `vlar collect-branches` folder"):
        load_branches(tmp_path)
    with pytest.raises(RuntimeError, match="start"):
        BranchRecorder()(0, torch.arange(1), None, None)


def _hand_built_branches(folder, generator, roots=60, k=4, steps=5, dim=39):
    """Branches whose real outcome is state[0] > 0 (the model's untrained head does not
    know it)."""
    states = torch.randn(roots * k, steps, dim, generator=generator)
    actions = torch.rand(roots * k, steps, 4, generator=generator) * 2 - 1
    labels = states[..., 0] > 0
    g = roots * k
    data = {
        "states": states,
        "actions": actions,
        "labels": labels,
        "predicted": torch.full((g, steps), 0.5),
        "root": torch.arange(roots).repeat_interleave(k),
        "child": torch.arange(k).repeat(roots),
        "episode_seed": torch.zeros(g, dtype=torch.long),
        "step": torch.zeros(g, dtype=torch.long),
        "task": torch.zeros(g, dtype=torch.long),
        "model_task": torch.full((g,), -1, dtype=torch.long),
    }
    folder.mkdir()
    save_file(data, str(folder / "branches.safetensors"))
    (folder / "info.json").write_text(json.dumps({"tasks": ["reach-v3"]}))
    return data


def test_the_tuned_head_learns_the_real_outcomes_and_leaves_the_dynamics(tmp_path):
    torch.manual_seed(0)
    config = StateEnsembleConfig(hidden=32, success_head="separate")
    StateEnsembleWorldModel(config).save_pretrained(tmp_path / "wm")
    _hand_built_branches(tmp_path / "branches", torch.Generator().manual_seed(1))
    cfg = TrainSuccessHeadConfig(
        world_model=tmp_path / "wm",
        branches=(tmp_path / "branches",),
        data_weight=0.0,
        out=tmp_path / "tuned",
        steps=300,
        lr=3e-3,
    )
    info = train_success_head(cfg, progress=False)
    before, after = info["val_before"], info["val_after"]
    assert after["bce"] < before["bce"] - 0.2 and after["auroc"] > 0.9 > before["auroc"]
    assert info["val_roots"] == 12  # 20% of 60 roots, their branches together
    old = StateEnsembleWorldModel.from_pretrained(tmp_path / "wm").ensemble.state_dict()
    new = StateEnsembleWorldModel.from_pretrained(tmp_path / "tuned").ensemble.state_dict()
    changed = {k for k in old if not torch.equal(old[k], new[k])}
    assert changed and all(k.startswith("success_") for k in changed)
    saved = json.loads((tmp_path / "tuned" / "config.json").read_text())
    assert saved["metrics"]["val_after"]["auroc"] == after["auroc"]
    assert (tmp_path / "tuned" / "train_success_head_config.json").is_file()
    # seeded: the same options give the same head
    again = train_success_head(
        TrainSuccessHeadConfig(**{**cfg.__dict__, "out": tmp_path / "again"}), progress=False
    )
    assert again["val_after"] == after
    with pytest.raises(FileExistsError, match="already exists"):
        train_success_head(cfg, progress=False)


def test_bad_tuning_input_is_named(tmp_path):
    torch.manual_seed(0)
    StateEnsembleWorldModel(StateEnsembleConfig(hidden=8)).save_pretrained(tmp_path / "shared")
    sep = StateEnsembleConfig(hidden=8, state_dim=6, action_dim=2, success_head="separate")
    StateEnsembleWorldModel(sep).save_pretrained(tmp_path / "small")
    good = StateEnsembleConfig(hidden=8, success_head="separate")
    StateEnsembleWorldModel(good).save_pretrained(tmp_path / "good")
    _hand_built_branches(tmp_path / "branches", torch.Generator().manual_seed(1), roots=5)

    def tune(world_model, **kw):
        cfg = dict(world_model=tmp_path / world_model, branches=(tmp_path / "branches",))
        cfg = {**cfg, "data_weight": 0.0, "out": tmp_path / "out", "steps": 2, **kw}
        return train_success_head(TrainSuccessHeadConfig(**cfg), progress=False)

    with pytest.raises(ValueError, match="shared success head"):
        tune("shared")
    with pytest.raises(ValueError, match="states of 39 and actions of 4"):
        tune("small")
    with pytest.raises(FileNotFoundError, match="naming its training data"):
        tune("small", data_weight=1.0)
    with pytest.raises(ValueError, match="branches is empty"):
        tune("small", branches=())
    with pytest.raises(FileNotFoundError, match="not a `vlar collect-branches` folder"):
        tune("small", branches=(tmp_path,))
    # the failed runs left nothing behind, and the corrected one runs
    assert not (tmp_path / "out.partial").exists()
    assert tune("good")["val_roots"] == 1 and (tmp_path / "out" / "model.safetensors").is_file()


def test_head_metrics_on_hand_counted_branches():
    p = torch.tensor([[0.1, 0.9], [0.2, 0.3], [0.6, 0.7]])
    label = torch.tensor([[False, True], [False, False], [False, False]])
    m = head_metrics(p, label, 0.5)
    # steps: said 3 (0.9, 0.6, 0.7), real 1, both 1; branches: said 0 and 2, real 0
    assert (m["precision"], m["recall"]) == (pytest.approx(1 / 3), 1.0)
    assert (m["branch_precision"], m["branch_recall"]) == (0.5, 1.0)
    assert (m["branches"], m["branches_said"], m["branches_real"]) == (3, 2, 1)
    assert m["auroc"] == 1.0  # the one success has the highest probability
