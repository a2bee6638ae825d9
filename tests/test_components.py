"""Typed component configs: the registry, JSON round trips, strict reading, chunks."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env

from vlar_torchrl import components
from vlar_torchrl.components import (
    BasePolicySpec,
    BestOfNPlannerSpec,
    GaussianProposalSpec,
    HorizonPlannerSpec,
    PaperPlannerSpec,
    PlannerSpec,
    PriorSpec,
    ProgressValueSpec,
    ReasonerPolicyArgs,
    ReasonerSpec,
    StateEnsembleWorldModelSpec,
    ValueSpec,
    WorldModelSpec,
)
from vlar_torchrl.policies import ScriptedExpert
from vlar_torchrl.policies.simulated_reasoner import make_simulated_reasoner
from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.search import MCTSConfig, MCTSPlanner
from vlar_torchrl.search.horizon import HorizonConfig, HorizonPlanner

TINY_HORIZON = {"horizon": 2, "continuation": 2, "num_children": 3, "num_expansions": 1}
TINY_HORIZON["max_depth"] = 1
TINY_SEARCH = {"num_samples": 4, "num_children": 3, "max_depth": 1}


def _env():
    return make_batched_env("reach", 1, MetaWorldConfig(render=False, return_sim_state=True))


def _actions(env, policy, steps=4, seed=3):
    reset = TensorDict({"episode_seed": torch.tensor([[seed]])}, batch_size=[1])
    td = env.rollout(steps, policy, tensordict=env.reset(reset), auto_reset=False)
    return td["action"]


def test_the_registry_lists_each_kinds_names():
    assert components.choices() == {
        "world_model": ("simulator", "state-ensemble"),
        "value": ("oracle", "progress", "success"),
        "planner": ("best-of-n", "cem", "horizon", "mppi", "paper"),
        "proposal": ("gaussian", "kde"),
        "base_policy": (
            "drifting-expert",
            "expert",
            "held-correction",
            "lerobot",
            "reasoner",
            "visuomotor",
        ),
    }
    assert PlannerSpec.get_choice_class("horizon") is HorizonPlannerSpec
    with pytest.raises(ValueError, match="unknown planner 'mcst': choose one of best-of-n"):
        PlannerSpec.get_choice_class("mcst")
    # a name is registered once, on its kind, and a spec knows its name
    with pytest.raises(ValueError, match="already registered"):
        PlannerSpec.register_subclass("paper")(BestOfNPlannerSpec)
    assert HorizonPlannerSpec().type == "horizon" and asdict(GaussianProposalSpec())["type"]


def test_a_spec_round_trips_through_json_and_builds_the_same_reasoner():
    # the reasoner policy's JSON options, translated into the typed spec
    args = {"alpha": 0.5, "search_every": 2, "horizon": {**TINY_HORIZON, "scales": [0.5, 1]}}
    spec = ReasonerPolicyArgs.from_dict(args).to_spec()
    assert spec.planner == HorizonPlannerSpec(
        horizon=HorizonConfig(**{**TINY_HORIZON, "scales": (0.5, 1.0)})
    )
    assert spec.base == BasePolicySpec("drifting-expert", {}) and spec.value.type == "oracle"
    text = json.dumps(asdict(spec))
    again = ReasonerSpec.from_dict(json.loads(text))
    assert again == spec and json.dumps(again.to_dict()) == text

    env = _env()
    direct = spec.build("reach", env)
    assert isinstance(direct.planner, HorizonPlanner)
    assert direct.config.alpha == 0.5 and direct.config.search_every == 2
    actions = _actions(env, direct)
    assert torch.equal(_actions(env, again.build("reach", env)), actions)
    # the `reasoner` policy factory builds the same reasoner from the same JSON
    assert torch.equal(_actions(env, make_simulated_reasoner("reach", env, **args)), actions)


def test_nested_components_round_trip():
    spec = ReasonerSpec(
        base=BasePolicySpec("expert", {"noise_std": 0.2}),
        world_model=StateEnsembleWorldModelSpec("runs/world-model"),
        value=ProgressValueSpec("runs/value"),
        planner=PaperPlannerSpec(
            search=MCTSConfig(num_children=4, time_budget_s=0.5),
            proposal=GaussianProposalSpec(std=0.2),
        ),
        prior=PriorSpec("runs/prior", per_task=False),
        chunk_size=None,
    )
    data = json.loads(json.dumps(spec.to_dict()))
    assert data["planner"]["proposal"] == {"type": "gaussian", "std": 0.2}
    assert ReasonerSpec.from_dict(data) == spec
    # a name alone stands for the defaults of that choice
    assert ReasonerSpec.from_dict({"planner": "paper"}).planner == PaperPlannerSpec()
    # best-of-N is Algorithm 1's tree one level deep, n children
    best = BestOfNPlannerSpec(n=3)
    assert best.search_config() == MCTSConfig(num_samples=3, num_children=3, max_depth=1)
    assert WorldModelSpec.from_dict({"type": "simulator"}).env_requirements() == {
        "return_sim_state": True
    }


@pytest.mark.parametrize(
    "options, match",
    [
        ({"alpah": 0.5}, r"unknown option 'alpah' of the reasoner policy: the valid ones are "),
        ({"horizon": {"horizn": 4}}, r"unknown option 'horizon\.horizn' of HorizonConfig"),
        ({"planner": "paper", "search": {"num_childen": 4}}, r"unknown option 'search\.num_c"),
        (
            {"search": {"num_children": 4}},
            r"search options are the paper planner's.*\"planner\": \"paper\"",
        ),
        ({"planner": "mcts"}, r"planner must be 'horizon', 'paper', 'cem' or 'mppi', got 'mcts'"),
        ({"planner": "cem", "mpc": {"topk": 2}}, r"unknown option 'mpc\.topk'"),
        ({"alpha": "high"}, r"option 'alpha' must be a number or null, got 'high'"),
        ({"search_every": 1.5}, r"option 'search_every' must be an integer, got 1\.5"),
        ({"imagine_frames": "yes"}, r"option 'imagine_frames' must be true or false"),
        (
            {"planner": "paper", "search": {"num_children": "8"}},
            r"'search\.num_children' must be an int",
        ),
        ({"horizon": {"scales": ["big"]}}, r"option 'horizon\.scales\[0\]' must be a number"),
        ({"horizon": 4}, r"option 'horizon' must be a JSON object or null, got 4"),
        ({"base_args": [1]}, r"option 'base_args' must be a JSON object or null"),
        ({"chunk_size": "3"}, r"option 'chunk_size' must be an integer or null"),
    ],
)
def test_unknown_keys_and_wrong_types_name_the_key(options, match, monkeypatch):
    def build(*args, **kwargs):
        raise AssertionError("built before the options were checked")

    monkeypatch.setattr(ReasonerSpec, "build", build)
    with pytest.raises(ValueError, match=match):
        make_simulated_reasoner("reach", None, **options)


def test_unknown_key_lists_the_valid_ones():
    with pytest.raises(ValueError) as err:
        make_simulated_reasoner("reach", None, horizon={"horizn": 4})
    assert "the valid ones are horizon, continuation, num_children" in str(err.value)
    with pytest.raises(ValueError) as err:
        ReasonerPolicyArgs.from_dict({"alpah": 0.5})
    for key in ("alpha", "search_every", "chunk_size", "horizon", "mpc"):
        assert key in str(err.value)


@pytest.mark.parametrize(
    "data, match",
    [
        ({"planner": {"type": "horizon", "horizon": {"horizn": 4}}}, r"'planner\.horizon\.horizn'"),
        ({"planner": {"type": "mcst"}}, r"unknown planner 'mcst': choose one of best-of-n, cem"),
        ({"planner": {"horizon": {}}}, r"option 'planner' needs its 'type': one of best-of-n"),
        ({"value": {"type": "progress"}}, r"option 'value\.path' of value 'progress' is required"),
        ({"value": {"type": "oracle", "scale": 2}}, r"unknown option 'value\.scale' of value "),
        ({"planner": {"type": "paper", "proposal": {"type": "gaussian", "std": "x"}}}, "std"),
        ({"alpha": 2.0}, r"alpha must be in \[0, 1\]"),
        ({"planner": {"type": "cem", "mpc": {"method": "mppi"}}}, "planner='cem' but mpc"),
        ({"world_model": {"type": "state-ensemble", "path": "wm"}}, "oracle value reads the"),
        ({"value": "latent"}, r"unknown value 'latent': choose one of oracle, progress"),
        ({"chunk_size": 4}, r"chunk_size is for the planners of whole chunks \(best-of-n, paper"),
    ],
)
def test_spec_errors_name_the_option(data, match):
    with pytest.raises(ValueError, match=match):
        ReasonerSpec.from_dict(data).validate()


def test_registering_needs_a_dataclass_of_the_kind():
    class NotADataclass(ValueSpec):
        pass

    with pytest.raises(TypeError, match="must be a dataclass"):
        ValueSpec.register_subclass("nope")(NotADataclass)
    with pytest.raises(TypeError, match="not a subclass of ValueSpec"):
        ValueSpec.register_subclass("nope")(HorizonPlannerSpec)
    assert "nope" not in ValueSpec.choices()


class ChunkedExpert(TensorDictModuleBase):
    """The scripted expert's action, repeated into a chunk of ``chunk`` actions."""

    def __init__(self, task: str, chunk: int = 3):
        super().__init__()
        self.expert = ScriptedExpert(task)
        self.chunk = chunk
        self.in_keys = list(self.expert.in_keys)
        self.out_keys = [("vla_action", "chunk")]

    def forward(self, td):
        action = self.expert(td.clone(False)).get("action")
        chunk = action.unsqueeze(-2).expand(*action.shape[:-1], self.chunk, action.shape[-1])
        td.set(("vla_action", "chunk"), chunk.clone())
        return td


def make_chunked_expert(task, env=None, chunk=3):
    return ChunkedExpert(task, chunk)


@pytest.mark.parametrize("proposal", ["gaussian", "kde"])
def test_chunk_size_is_reachable_for_the_paper_planner(proposal, tmp_path):
    KDEPrior(torch.rand(300, 12) * 2 - 1).save_pretrained(tmp_path / "prior")  # 3 x 4 actions
    env = _env()
    policy = make_simulated_reasoner(
        "reach",
        env,
        base="test_components:make_chunked_expert",
        base_args={"chunk": 3},
        chunk_size=3,
        planner="paper",
        proposal=proposal,
        prior=str(tmp_path / "prior"),
        search=TINY_SEARCH,
    )
    assert isinstance(policy.planner, MCTSPlanner) and policy.config.chunk_size == 3
    assert tuple(policy.planner.world_model.action_spec.shape) == (3, 4)
    td = _actions_and_stats(env, policy)
    assert td["reasoner", "searched"][0].tolist() == [True, False, False, True, False, False]
    assert td["reasoner", "chunk"].shape == (1, 6, 3, 4)
    with pytest.raises(ValueError, match="the horizon planner holds a correction"):
        make_simulated_reasoner("reach", env, chunk_size=3, planner="horizon")


def _actions_and_stats(env, policy):
    reset = TensorDict({"episode_seed": torch.tensor([[0]])}, batch_size=[1])
    return env.rollout(6, policy, tensordict=env.reset(reset), auto_reset=False)


def test_the_registry_names_the_reasoner_factory_by_its_import_path():
    from vlar_torchrl.components import make_reasoner_from_spec, make_reasoner_policy
    from vlar_torchrl.policies.registry import REASONER_FACTORY, load_policy_factory

    assert load_policy_factory(REASONER_FACTORY) is make_reasoner_policy is make_simulated_reasoner
    assert load_policy_factory("reasoner").env_requirements({}) == {"return_sim_state": True}
    # a typed spec as --policy-args of the factory vlar_torchrl.components:make_reasoner_from_spec
    needs = make_reasoner_from_spec.env_requirements
    assert needs({}) == {"return_sim_state": True}
    visuomotor = {"base": {"policy": "visuomotor", "args": {"path": "runs/policy"}}}
    assert needs(visuomotor) == {"render": True, "return_sim_state": True}


# ------------------------------------------------------------- the reasoner's typed flags
def test_reasoner_flags_are_the_json_options(tmp_path, capsys):
    """``--reasoner.FIELD`` and ``--reasoner.horizon.FIELD`` flags give the run of the same
    options in ``--policy-args`` (merged over them, a flag winning), saved as one JSON
    object; a flag of the wrong type is refused by the parser, and a flag for another
    policy is refused before any env starts."""
    from vlar_torchrl.cli import main
    from vlar_torchrl.evaluation import read_episodes

    common = ["--suite", "reach", "--episodes", "1", "--env.max-steps", "12", "--num-envs", "1"]
    inline = {"alpha": 0.3, "horizon": {**TINY_HORIZON, "continuation": 3}}
    flagged = tmp_path / "flags"
    code = main(
        ["eval", "--policy", "reasoner", "--out", str(flagged), *common,
         "--policy-args", json.dumps({"horizon": TINY_HORIZON}),
         "--reasoner.alpha", "0.3", "--reasoner.horizon.continuation", "3"]
    )  # fmt: skip
    assert code == 0, capsys.readouterr().err
    saved = json.loads((flagged / "config.json").read_text())
    assert json.loads(saved["policy_args"]) == inline and "reasoner" not in saved
    plain = tmp_path / "json"
    code = main(["eval", "--policy", "reasoner", "--out", str(plain), *common,
                 "--policy-args", json.dumps(inline)])  # fmt: skip
    assert code == 0

    def outcome(run):
        return [(e["length"], e["return"], e["searches"]) for e in read_episodes(run / "eval.mcap")]

    assert outcome(flagged) == outcome(plain) and outcome(plain)[0][2] > 0
    # the flags resume the run of the same options given as JSON
    code = main(["eval", "--policy", "reasoner", "--out", str(plain), *common,
                 "--reasoner.alpha", "0.3", "--policy-args",
                 json.dumps({"horizon": inline["horizon"]})])  # fmt: skip
    assert code == 0 and "different configuration" not in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:  # tyro checks the type
        main(["eval", "--policy", "reasoner", "--reasoner.alpha", "high", *common])
    assert exit_info.value.code == 2
    code = main(["eval", "--policy", "expert", "--reasoner.horizon.horizon", "4",
                 "--out", str(tmp_path / "expert"), *common])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "--reasoner.* options (horizon) are the reasoner policy's" in err
    assert not (tmp_path / "expert").exists()
