"""The reasoner's peers: Gaussian candidates (the sampling ablation and best-of-N), and
TorchRL's CEM and MPPI on the value-delta planning env, warm-started at the proposal."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from toy_world import PointMassWorld, distance_value

from vlar_torchrl.gaussian_proposal import GaussianProposal
from vlar_torchrl.reasoner import ReasonerConfig, VLAReasoner
from vlar_torchrl.search import MCTSConfig, MCTSPlanner
from vlar_torchrl.search.mpc import MPCConfig, MPCPlanner
from vlar_torchrl.search.value_delta_env import ValueDeltaEnv

GOAL = torch.tensor([0.5, 0.5])


def _roots(n=3, proposal=0.1):
    return TensorDict(
        {
            "observation": {"state": torch.zeros(n, 2), "marker": torch.zeros(n, 1)},
            ("reasoner", "proposal"): torch.full((n, 2), proposal),
            ("reasoner", "rng_key"): torch.arange(n),
        },
        batch_size=[n],
    )


def test_gaussian_children_are_clipped_noise_around_the_anchor():
    proposal = GaussianProposal(dim=2, std=0.3, low=-0.5, high=0.5)
    g = torch.Generator().manual_seed(0)
    anchor = torch.tensor([[0.0, 0.45]])
    children, log_prob = proposal.expand(anchor, 4000, 4000, generator=g)
    assert children.shape == (1, 4000, 2) and log_prob.shape == (1, 4000)
    assert float(children.min()) >= -0.5 and float(children.max()) <= 0.5
    assert abs(float(children[0, :, 0].std()) - 0.3) < 0.03  # unclipped side: sigma
    assert abs(float(children[0, :, 0].mean())) < 0.03
    # nearer the anchor is likelier
    near, far = proposal.log_prob_around(torch.tensor([[0.0, 0.4], [0.3, 0.0]]), anchor)
    assert near > far
    again = proposal.expand(anchor, 4000, 4000, generator=torch.Generator().manual_seed(0))[0]
    assert torch.equal(children, again)
    with_anchor, _ = proposal.expand(anchor, 8, 3, include_anchor=True, generator=g)
    assert torch.equal(with_anchor[0, 0], anchor[0])
    with pytest.raises(ValueError, match="std must be finite and > 0"):
        GaussianProposal(dim=2, std=0.0)
    with pytest.raises(ValueError, match="anchor must be"):
        proposal.expand(torch.zeros(1, 3), 8, 3)


def test_best_of_n_keeps_the_highest_value_perturbation():
    n = 16
    planner = MCTSPlanner(
        PointMassWorld(),
        distance_value(),
        MCTSConfig(num_samples=n, num_children=n, max_depth=1, include_proposal=True),
        prior=GaussianProposal(dim=2, std=0.3),
    )
    td = planner(_roots())
    stats = td["reasoner", "search"]
    assert stats["child_action"].shape == (3, n, 2)
    values = torch.exp(-(stats["child_action"] - GOAL).norm(dim=-1))  # s' = a from s = 0
    assert torch.equal(stats["chosen"], values.argmax(-1))
    assert torch.allclose(
        td["reasoner", "action"], stats["child_action"][torch.arange(3), stats["chosen"]]
    )
    # the proposal is one candidate, and best-of-N never does worse than it
    assert torch.equal(stats["child_action"][:, 0], torch.full((3, 2), 0.1))
    assert bool((values.max(-1).values >= values[:, 0]).all())


def test_value_delta_env_steps_offsets_from_the_anchor_and_telescopes():
    env = ValueDeltaEnv(PointMassWorld(), distance_value(), action_scale=0.1)
    roots = _roots(2).select("observation")
    start = env.reset(roots, anchor=torch.tensor([[0.2, 0.0], [0.9, 0.9]]))
    offsets = torch.tensor([[1.0, 1.0], [5.0, 5.0]])
    first = env.step(start.clone().set("action", offsets))["next"]
    # a = clip(anchor + 0.1 u): [0.3, 0.1], and [1.4, 1.4] clipped to the bounds [1, 1]
    assert torch.allclose(first["observation", "state"], torch.tensor([[0.3, 0.1], [1.0, 1.0]]))
    second = env.step(first.clone().set("action", offsets))["next"]
    total = first["reward"] + second["reward"]
    final = torch.exp(-(second["observation", "state"] - GOAL).norm(dim=-1, keepdim=True))
    assert torch.allclose(total, final)  # V(s_2) - V(s_0), with V(s_0) taken as 0
    assert torch.allclose(second["planner", "value"], final)
    with pytest.raises(KeyError, match="anchor="):
        env.reset(_roots(2).select("observation"))


@pytest.mark.parametrize("method", ["cem", "mppi"])
def test_mpc_planners_improve_on_the_proposal_and_are_seeded(method):
    def plan(seed, scale=0.3):
        config = MPCConfig(
            method=method,
            planning_horizon=1,
            optim_steps=4,
            num_candidates=32,
            top_k=4,
            temperature=20.0,
            action_scale=scale,
            seed=seed,
        )
        planner = MPCPlanner(PointMassWorld(), distance_value(), config)
        return planner(_roots())

    td = plan(0)
    action = td["reasoner", "action"]
    assert action.shape == (3, 2)
    before = (torch.full((2,), 0.1) - GOAL).norm()
    after = (action - GOAL).norm(dim=-1)
    assert bool((after < before - 0.1).all()), (after, before)
    stats = td["reasoner", "search"]
    assert bool((stats["chosen"] == 0).all()) and not bool(stats["fallback"].any())
    assert torch.equal(stats["child_action"][:, 0], action)
    assert float(stats["child_count"][0, 0]) == 4 * 32
    assert bool((stats["model_time_s"] > 0).all())
    assert torch.equal(plan(0)["reasoner", "action"], action)
    assert not torch.equal(plan(1)["reasoner", "action"], action)
    # warm start: with a tiny sigma the plan stays at the proposal
    near = plan(0, scale=1e-4)["reasoner", "action"]
    assert torch.allclose(near, torch.full((3, 2), 0.1), atol=1e-3)


def test_reasoner_blends_an_mpc_plan_and_refuses_bad_options():
    policy = TensorDictModule(
        lambda s: torch.full((*s.shape[:-1], 2), 0.1),
        in_keys=[("observation", "state")],
        out_keys=["action"],
    )
    planner = MPCPlanner(PointMassWorld(), distance_value(), MPCConfig(num_candidates=8))
    reasoner = VLAReasoner(policy, config=ReasonerConfig(alpha=0.5), planner=planner)
    td = reasoner(_roots().exclude("reasoner"))
    planned = td["reasoner", "search", "child_action"][:, 0]
    assert torch.allclose(td["action"], 0.5 * 0.1 + 0.5 * planned)
    with pytest.raises(ValueError, match="or planner="):
        VLAReasoner(policy, config=ReasonerConfig())
    with pytest.raises(ValueError, match="top_k=9 > num_candidates=8"):
        MPCConfig(num_candidates=8, top_k=9).validate()
    with pytest.raises(ValueError, match="method must be one of"):
        MPCConfig(method="random-shooting").validate()


@pytest.mark.parametrize(
    "options",
    [
        {"planner": "cem", "mpc": {"num_candidates": 4, "top_k": 2, "optim_steps": 1}},
        {"planner": "mppi", "mpc": {"num_candidates": 4, "top_k": 2, "optim_steps": 1}},
        {
            "planner": "paper",
            "proposal": "gaussian",
            "search": {"num_samples": 4, "num_children": 4, "max_depth": 1},
        },
    ],
    ids=["cem", "mppi", "best-of-4"],
)
def test_peers_run_in_vlar_eval_and_log_their_searches(tmp_path, options):
    """The peers are `reasoner` options of `vlar eval`: simulator and oracle value, on
    Meta-World, every decision's search in the MCAP log."""
    import json

    from vlar_torchrl.envs import MetaWorldConfig

    from vlar_torchrl.evaluation import EvalConfig, evaluate
    from vlar_torchrl.evaluation.inspect_run import inspect_mcap

    cfg = EvalConfig(
        policy="reasoner",
        policy_args=json.dumps({"base": "expert", **options}),
        suite="reach",
        episodes=1,
        num_envs=1,
        out=tmp_path / "eval",
        env=MetaWorldConfig(render=False, max_steps=6),
    )
    result = evaluate(cfg, progress=False)
    assert result["overall"]["episodes"] == 1
    summary = inspect_mcap(tmp_path / "eval")
    assert summary["search"]["searches"] == 6
    assert summary["search"]["fallback_rate"] == 0


def test_a_plan_that_ends_earns_nothing_more_and_keeps_its_value():
    env = ValueDeltaEnv(PointMassWorld(done_within=0.3), distance_value(), action_scale=1.0)
    start = env.reset(_roots(1).select("observation"), anchor=torch.zeros(1, 2))
    steps = env.rollout(
        3,
        lambda td: td.set("action", torch.full((1, 2), 0.4)),  # 0.4, 0.8, 1.2
        auto_reset=False,
        tensordict=start,
        break_when_any_done=False,
    )
    ended = steps["next", "planner", "ended"][0, :, 0]
    assert ended.tolist() == [True, True, True]  # 0.14 from the goal after one step
    assert not bool(steps["next", "done"].any())  # so TorchRL's rollouts reset nothing
    reward = steps["next", "reward"][0, :, 0]
    assert torch.isclose(reward[0], torch.exp(torch.tensor(-0.1 * 2**0.5)))
    assert bool((reward[1:] == 0).all())
    assert bool((steps["next", "planner", "value"][0, :, 0] == reward[0]).all())


@pytest.mark.parametrize("method", ["cem", "mppi"])
def test_mpc_plans_that_end_early_are_scored_where_they_ended(method):
    # TorchRL's planners reset the plans that reach done halfway through their horizon
    # (step_and_maybe_reset, which resets from nothing but a mask); the planning env is
    # never done, so they plan on
    config = MPCConfig(
        method=method,
        planning_horizon=3,
        optim_steps=2,
        num_candidates=16,
        top_k=4,
        temperature=20.0,
        action_scale=0.3,
    )
    planner = MPCPlanner(PointMassWorld(done_within=0.3), distance_value(), config)
    roots = _roots(proposal=-0.1)
    roots["observation", "state"] = torch.full((3, 2), 0.3)  # many plans end at step 1
    action = planner(roots)["reasoner", "action"]
    assert action.shape == (3, 2) and bool(torch.isfinite(action).all())


@pytest.mark.parametrize("method", ["cem", "mppi"])
def test_mpc_with_a_value_that_scores_nothing_falls_back_to_the_proposal(method):
    """A value whose every score is NaN (say, NaN weights) leaves no finite plan: the
    search is a fallback, and the reasoner executes the base action exactly; a value with
    one finite score per root is no fallback."""
    nan_value = TensorDictModule(
        lambda s: torch.full((*s.shape[:-1], 1), float("nan")),
        in_keys=[("observation", "state")],
        out_keys=["state_value"],
    )
    config = MPCConfig(method=method, num_candidates=4, top_k=2, optim_steps=2)
    planner = MPCPlanner(PointMassWorld(), nan_value, config)
    action, stats = planner.search(_roots())
    assert stats["fallback"].all() and torch.equal(action, torch.full((3, 2), 0.1))
    policy = TensorDictModule(
        lambda s: torch.full((*s.shape[:-1], 2), 0.1),
        in_keys=[("observation", "state")],
        out_keys=["action"],
    )
    reasoner = VLAReasoner(policy, config=ReasonerConfig(alpha=0.3), planner=planner)
    with pytest.warns(RuntimeWarning, match="non-finite"):
        td = reasoner(_roots().exclude("reasoner"))
    assert torch.equal(td["action"], torch.full((3, 2), 0.1))
    fine = MPCPlanner(PointMassWorld(), distance_value(), config)
    assert not fine.search(_roots())[1]["fallback"].any()
