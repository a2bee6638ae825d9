"""A committee of world models: the horizon search imagines each child in every member
and scores it by the members' scores combined."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env

from vlar_torchrl.components import ReasonerPolicyArgs
from vlar_torchrl.components.world_model import CommitteeWorldModelSpec, world_model_spec_for
from vlar_torchrl.evaluation import EpisodeLogWriter, format_inspect, inspect_mcap
from vlar_torchrl.evaluation.mcap_topics import SEARCH_TOPIC
from vlar_torchrl.evaluation.search_log import search_records
from vlar_torchrl.policies import ScriptedExpert
from vlar_torchrl.policies.registry import reasoner_env_requirements
from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.reasoner import VLAReasoner
from vlar_torchrl.reasoner_io import SpecReasoner
from vlar_torchrl.search import check_search_stats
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
    # each member's own score of each child is kept beside the combined one
    both = torch.stack([h["child_q"], p["child_q"]], -1)
    assert torch.allclose(mean["child_member_q"], both)
    assert torch.allclose(least["child_member_q"], both)
    assert "child_member_q" not in h.keys()  # one world model: no members to record
    check_search_stats(mean, num_children=CFG.num_children, action_shape=(4,))
    empty = HorizonPlanner(WorldModelCommittee([hist, plain]), policy, value, CFG).empty_stats(2)
    assert set(empty.keys()) == set(mean.keys())  # searched and unsearched steps stack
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
        return env.rollout(4, reasoner, tensordict=td, auto_reset=False)

    reasoner = SpecReasoner.from_spec(spec, "reach")
    assert isinstance(reasoner.planner.world_model, WorldModelCommittee)
    expected = actions(reasoner)
    folder = tmp_path / "saved"
    reasoner.save_pretrained(folder)
    shutil.rmtree(parts / "hist")
    shutil.rmtree(parts / "plain")  # the saved folder holds both members
    assert {"world_model_0", "world_model_1"} <= {p.name for p in folder.iterdir()}
    again = SpecReasoner.from_pretrained(folder)
    assert again.reasoner_spec.world_model.type == "committee"
    assert torch.equal(actions(again)["action"], expected["action"])


def test_the_members_scores_reach_the_mcap_log(parts, tmp_path):
    hist = StateEnsembleWorldModel.from_pretrained(parts / "hist")
    plain = StateEnsembleWorldModel.from_pretrained(parts / "plain")
    value = ProgressValue.from_pretrained(parts / "v").eval()
    planner = HorizonPlanner(
        WorldModelCommittee([hist, plain]), ScriptedExpert("reach"), value, CFG
    )
    reasoner = VLAReasoner(ScriptedExpert("reach"), planner=planner)
    config = MetaWorldConfig(render=False, max_steps=8, state_history=2)
    env = make_batched_env("reach", 1, config)
    td = env.reset(TensorDict({"episode_seed": torch.tensor([[5]])}, [1]))
    traj = env.rollout(5, reasoner, tensordict=td, auto_reset=False)[0]
    records = search_records(traj)
    assert records and all(len(c["member_q"]) == 2 for r in records for c in r["children"])
    searched = traj["reasoner", "search", "child_member_q"][
        traj["reasoner", "searched"].reshape(-1)
    ]
    assert records[0]["children"][1]["member_q"] == pytest.approx(searched[0, 1].tolist())
    path = tmp_path / "eval.mcap"
    log = EpisodeLogWriter(path)
    summary = {"episode": "reach-v3/0", "task": "reach-v3", "episode_index": 0}
    log.write_episode(
        {**summary, "success": False, "length": traj.shape[0], "policy": "reasoner"},
        states=traj["observation", "state"].numpy(),
        actions=traj["action"].numpy(),
        rewards=traj["next", "reward"].reshape(-1).numpy(),
        successes=traj["next", "success"].reshape(-1).numpy(),
        search=records,
    )
    log.close()
    with open(path, "rb") as f:
        messages = [
            json.loads(m.data)
            for _, channel, m in make_reader(f).iter_messages()
            if channel.topic == SEARCH_TOPIC
        ]
    assert len(messages) == len(records)
    read = [c["member_q"] for c in messages[0]["children"]]
    assert read == [c["member_q"] for c in records[0]["children"]]  # JSON keeps the floats
    # vlar inspect: how far the members' scores of a child lie apart, and how often they
    # pick the same best child
    scores = np.array([[c["member_q"] for c in r["children"]] for r in records])  # [n, k, M]
    summary = inspect_mcap(path)["search"]
    assert summary["member_spread"] == pytest.approx((scores.max(2) - scores.min(2)).mean())
    same = (scores.argmax(1)[:, 0] == scores.argmax(1)[:, 1]).mean()
    assert summary["members_agree_rate"] == pytest.approx(same)
    assert "committee: members' score spread" in format_inspect(inspect_mcap(path))
