"""A committee of world models: the horizon search imagines each child in every member
and scores it by the members' scores combined."""

from __future__ import annotations

import shutil

import pytest
import torch
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env

from vlar_torchrl.components import ReasonerPolicyArgs
from vlar_torchrl.components.world_model import CommitteeWorldModelSpec, world_model_spec_for
from vlar_torchrl.policies import ScriptedExpert
from vlar_torchrl.policies.registry import reasoner_env_requirements
from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.reasoner_io import SpecReasoner
from vlar_torchrl.search.horizon import HorizonConfig, HorizonPlanner
from vlar_torchrl.values import ProgressValue, ProgressValueConfig
from vlar_torchrl.world_models import StateEnsembleConfig, StateEnsembleWorldModel
from vlar_torchrl.world_models.committee import WorldModelCommittee

CFG = HorizonConfig(horizon=2, continuation=2, num_children=4)


@pytest.fixture
def parts(tmp_path):
    """Untrained parts (what matters is that the members differ): a world model that
    reads 2 previous steps, one that reads none, a state value and a prior."""
    torch.manual_seed(0)
    folder = tmp_path / "parts"
    for name, history in (("hist", 2), ("plain", 0), ("hist1", 1)):
        config = StateEnsembleConfig(members=2, hidden=16, history=history)
        StateEnsembleWorldModel(config).save_pretrained(folder / name)
    ProgressValue(ProgressValueConfig(input="state", hidden=16)).save_pretrained(folder / "v")
    KDEPrior(torch.rand(300, 4) * 2 - 1).save_pretrained(folder / "prior")
    return folder


def _roots():
    env = make_batched_env("reach", 2, MetaWorldConfig(render=False, state_history=2))
    roots = env.reset(TensorDict({"episode_seed": torch.tensor([[3], [4]])}, [2]))
    roots["reasoner", "proposal"] = torch.zeros(2, 4)
    return roots


def test_each_child_is_scored_by_every_member_combined(parts):
    hist = StateEnsembleWorldModel.from_pretrained(parts / "hist")
    plain = StateEnsembleWorldModel.from_pretrained(parts / "plain")
    value = ProgressValue.from_pretrained(parts / "v").eval()
    policy = ScriptedExpert("reach")
    roots = _roots()

    def search(model):
        return HorizonPlanner(model, policy, value, CFG).search(roots.clone())[1]

    h, p = search(hist), search(plain)
    assert not torch.allclose(h["child_q"], p["child_q"])  # the members disagree
    assert torch.equal(h["child_correction"], p["child_correction"])  # on the same children
    mean = search(WorldModelCommittee([hist, plain]))
    least = search(WorldModelCommittee([hist, plain], combine="min"))
    assert torch.allclose(mean["child_q"], (h["child_q"] + p["child_q"]) / 2)
    assert torch.allclose(least["child_q"], torch.minimum(h["child_q"], p["child_q"]))
    assert torch.equal(mean["world_model_steps"], h["world_model_steps"] + p["world_model_steps"])
    budget = HorizonPlanner(hist, policy, value, CFG).world_model_steps_per_control_step
    committee = HorizonPlanner(WorldModelCommittee([hist, plain]), policy, value, CFG)
    assert committee.world_model_steps_per_control_step == 2 * budget
    # the member without history is given the roots without it, in either order
    assert torch.allclose(search(WorldModelCommittee([plain, hist]))["child_q"], mean["child_q"])
    # the same seed, the same search
    assert torch.equal(search(WorldModelCommittee([hist, plain]))["child_q"], mean["child_q"])


def test_a_committee_refuses_what_it_cannot_combine(parts):
    hist = StateEnsembleWorldModel.from_pretrained(parts / "hist")
    plain = StateEnsembleWorldModel.from_pretrained(parts / "plain")
    with pytest.raises(ValueError, match="at least two world models"):
        WorldModelCommittee([hist])
    with pytest.raises(ValueError, match="combine must be one of"):
        WorldModelCommittee([hist, plain], combine="max")
    chunked = StateEnsembleWorldModel(StateEnsembleConfig(members=2, hidden=8, chunk_size=3))
    with pytest.raises(ValueError, match="member 1 steps actions of shape"):
        WorldModelCommittee([plain, chunked])
    with pytest.raises(TypeError, match="not a TorchRL ModelBasedEnvBase"):
        WorldModelCommittee([plain, torch.nn.Linear(2, 2)])
    value = ProgressValue.from_pretrained(parts / "v").eval()
    deep = HorizonConfig(horizon=2, continuation=2, num_children=4, num_expansions=3, max_depth=2)
    with pytest.raises(ValueError, match="use max_depth 1"):
        HorizonPlanner(WorldModelCommittee([hist, plain]), ScriptedExpert("reach"), value, deep)
    with pytest.raises(ValueError, match="combine must be one of"):
        CommitteeWorldModelSpec(
            paths=(str(parts / "hist"), str(parts / "plain")), combine="max"
        ).validate()
    with pytest.raises(ValueError, match="at least two world model folders"):
        CommitteeWorldModelSpec(paths=(str(parts / "hist"),)).validate()


def test_the_reasoner_option_env_and_planner_of_a_committee(parts):
    members = [str(parts / "hist"), str(parts / "plain")]
    spec = world_model_spec_for(members, combine="min")
    assert isinstance(spec, CommitteeWorldModelSpec) and spec.combine == "min"
    # the env gives what every member reads, and the reasoner's env is asked for it
    assert spec.env_requirements() == {"state_history": 2}
    assert reasoner_env_requirements({"world_model": members})["state_history"] == 2
    other = world_model_spec_for([str(parts / "hist"), str(parts / "hist1")])
    with pytest.raises(ValueError, match="need different envs.*state_history=1"):
        other.env_requirements()
    args = {"world_model": members, "value": str(parts / "v"), "prior": str(parts / "prior")}
    with pytest.raises(ValueError, match="horizon search only, not the cem planner"):
        ReasonerPolicyArgs.from_dict({**args, "planner": "cem"}).to_spec().validate()
    built = ReasonerPolicyArgs.from_dict({**args, "world_model_combine": "min"}).to_spec()
    assert built.world_model.combine == "min" and built.planner.type == "horizon"
    with pytest.raises(ValueError, match="combine must be one of"):
        ReasonerPolicyArgs.from_dict({**args, "world_model_combine": "best"}).to_spec().validate()


def test_a_reasoner_with_a_committee_saves_every_member(parts, tmp_path):
    spec = {
        "base": {"policy": "drifting-expert", "args": {"seed": 3}},
        "world_model": {"type": "committee", "paths": [str(parts / "hist"), str(parts / "plain")]},
        "value": {"type": "progress", "path": str(parts / "v")},
        "prior": {"path": str(parts / "prior")},
        "planner": {"type": "horizon", "horizon": {"horizon": 2, "continuation": 2}},
    }

    def actions(reasoner):
        config = MetaWorldConfig(render=False, max_steps=20, state_history=2)
        env = make_batched_env("reach", 1, config)
        td = env.reset(TensorDict({"episode_seed": torch.tensor([[4]])}, [1]))
        return env.rollout(4, reasoner, tensordict=td, auto_reset=False)["action"]

    reasoner = SpecReasoner.from_spec(spec, "reach")
    assert isinstance(reasoner.planner.world_model, WorldModelCommittee)
    expected = actions(reasoner)
    folder = tmp_path / "saved"
    reasoner.save_pretrained(folder)
    shutil.rmtree(parts / "hist")
    shutil.rmtree(parts / "plain")  # the saved folder holds both members
    assert {"world_model_0", "world_model_1"} <= {p.name for p in folder.iterdir()}
    again = SpecReasoner.from_pretrained(folder)
    assert again.spec.world_model.type == "committee"
    assert torch.equal(actions(again), expected)
