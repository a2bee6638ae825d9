"""The planner contract (vlar_torchrl/search/contract.py): every planner of the reasoner is
a ``Planner``, the statistics each writes are ``SearchStats``, the readers take their keys
from it, and no module of the package grows past 500 lines."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from vlar_torchrl.envs.point_mass import PointMassEnv, PointMassExpert

from vlar_torchrl.components import (
    BestOfNPlannerSpec,
    CEMPlannerSpec,
    GaussianProposalSpec,
    HorizonPlannerSpec,
    MPPIPlannerSpec,
    PaperPlannerSpec,
    PlannerSpec,
)
from vlar_torchrl.evaluation.mcap_topics import _SEARCH_SCHEMA
from vlar_torchrl.evaluation.search_log import search_records
from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.reasoner import ReasonerConfig, VLAReasoner
from vlar_torchrl.search import (
    CorrectionPlanner,
    MCTSConfig,
    MCTSPlanner,
    Planner,
    SearchStats,
    check_search_stats,
    empty_search_stats,
    search_stats,
)
from vlar_torchrl.search.config import HorizonConfig
from vlar_torchrl.search.contract import CHILD_FIELDS, FIELDS, OPTIONAL_FIELDS, ROOT_FIELDS
from vlar_torchrl.search.horizon import HorizonPlanner
from vlar_torchrl.search.mpc import MPCConfig, MPCPlanner
from vlar_torchrl.values import OracleRewardValue
from vlar_torchrl.world_models import SimulatorWorldModel

ROOT = Path(__file__).resolve().parents[1]
TASK = "point-reach"


def world_model(render: bool = False) -> SimulatorWorldModel:
    return SimulatorWorldModel(
        lambda: PointMassEnv(TASK, render=render, return_sim_state=True), pool_size=2
    )


def roots(batch: int = 2, render: bool = False) -> TensorDict:
    env = PointMassEnv(TASK, render=render, return_sim_state=True)
    tds = [env.reset(TensorDict({"episode_seed": torch.tensor([s])})) for s in range(batch)]
    td = torch.stack(tds)
    td["reasoner", "proposal"] = torch.zeros(batch, 2)
    td["reasoner", "rng_key"] = torch.arange(batch)
    return td


# one spec per registered planner, small enough to run in a second
SPECS = {
    "paper": PaperPlannerSpec(
        search=MCTSConfig(num_samples=8, num_children=3, max_depth=2),
        proposal=GaussianProposalSpec(0.2),
    ),
    "best-of-n": BestOfNPlannerSpec(n=3),
    "horizon": HorizonPlannerSpec(
        horizon=HorizonConfig(
            horizon=2, continuation=2, num_children=3, num_expansions=2, correction_dims=None
        )
    ),
    "cem": CEMPlannerSpec(mpc=MPCConfig(method="cem", num_candidates=4, top_k=2)),
    "mppi": MPPIPlannerSpec(mpc=MPCConfig(method="mppi", num_candidates=4, top_k=2)),
}


def build(name: str):
    model = world_model()
    value = OracleRewardValue(reward_scale=1.0)
    return SPECS[name].build(model, value, PointMassExpert(TASK), None)


def test_every_registered_planner_is_covered():
    assert set(SPECS) == set(PlannerSpec.choices())


@pytest.mark.parametrize("name", sorted(SPECS))
def test_each_planner_is_a_planner_and_writes_search_stats(name):
    planner = build(name)
    assert isinstance(planner, Planner)
    assert isinstance(planner, CorrectionPlanner) == (planner.acts_by == "correction")
    assert planner.acts_by in ("action", "correction")
    td = planner(roots())
    stats = td["reasoner", "search"]
    k = stats["child_q"].shape[-1]
    expected_k = {"cem": 1, "mppi": 1}.get(name, 3)
    assert k == expected_k
    checked = check_search_stats(stats, num_children=expected_k, action_shape=(2,))
    assert isinstance(checked, SearchStats) and checked.batch_size == torch.Size([2])
    # the unsearched statistics have the searched ones' keys, shapes and dtypes
    empty = planner.empty_stats(2)
    check_search_stats(empty, num_children=expected_k, action_shape=(2,))
    layout = lambda t: {key: (v.shape, v.dtype) for key, v in t.items()}  # noqa: E731
    assert layout(empty) == layout(stats)
    assert empty["chosen"].tolist() == [-1, -1]
    # the keys are written in SearchStats' order
    order = [f.name for f in FIELDS]
    assert list(stats.keys()) == [key for key in order if key in stats.keys()]
    # the action the planner writes is its search's action
    action, again = planner.search(roots())
    assert td["reasoner", "action"].shape == action.shape == (2, 2)
    assert torch.equal(td["reasoner", "action"], action)
    assert torch.equal(again["chosen"], stats["chosen"])


def test_the_correction_planner_states_its_horizon_and_budget():
    planner = build("horizon")
    assert isinstance(planner, HorizonPlanner) and isinstance(planner, CorrectionPlanner)
    assert planner.horizon == 2 and planner.default_alpha == 0.0
    assert planner.world_model_steps_per_control_step == 2 * 3 * (2 + 2) / 2
    stats = planner(roots())["reasoner", "search"]
    assert set(stats.keys()) >= {"child_correction", "world_model_steps"}
    assert not isinstance(build("paper"), CorrectionPlanner)
    assert isinstance(build("cem"), MPCPlanner) and isinstance(build("paper"), MCTSPlanner)


def test_mcts_frames_validate_as_search_stats():
    prior = KDEPrior(torch.rand(200, 2) * 2 - 1)
    frames = {"chosen": {"chosen_image"}, "children": {"chosen_image", "child_image"}}
    for record, keys in frames.items():
        config = MCTSConfig(num_samples=8, num_children=3, max_depth=1, record_images=record)
        planner = MCTSPlanner(world_model(render=True), OracleRewardValue(1.0), config, prior=prior)
        stats = planner(roots(render=True))["reasoner", "search"]
        checked = check_search_stats(stats, num_children=3, action_shape=(2,))
        assert {f.name for f in OPTIONAL_FIELDS if getattr(checked, f.name) is not None} == keys
        assert checked.chosen_image.shape == (2, 3, 32, 32)
        empty = planner.empty_stats(2)
        assert set(empty.keys()) == set(stats.keys())


def test_an_object_without_the_contract_is_not_a_planner():
    class Half(torch.nn.Module):
        world_model, action_shape, state_keys = None, (2,), []

        def search(self, roots):
            return None

    assert not isinstance(Half(), Planner)


def test_search_stats_checks_its_keys_dtypes_and_shapes():
    stats = empty_search_stats(4, 2, (3, 2), "cpu")
    assert check_search_stats(stats, num_children=2, action_shape=(3, 2)).child_action.shape == (
        4,
        2,
        3,
        2,
    )
    # a [T, B] stack of them (a rollout) checks the same
    check_search_stats(torch.stack([stats, stats]), num_children=2)
    with pytest.raises(ValueError, match="lack 'time_s'"):
        check_search_stats(stats.exclude("time_s"))
    with pytest.raises(ValueError, match=r"unknown search statistics \['q'\]"):
        check_search_stats(stats.clone().set("q", torch.zeros(4)))
    bad = stats.clone().set("chosen", torch.zeros(4, dtype=torch.int32))
    with pytest.raises(ValueError, match="'chosen' must be torch.int64"):
        check_search_stats(bad)
    with pytest.raises(ValueError, match="'k' dims"):
        check_search_stats(stats, num_children=3)
    with pytest.raises(ValueError, match="'action' dims"):
        check_search_stats(stats, action_shape=(6,))
    wrong = stats.clone().set("child_q", torch.zeros(4, 5))
    with pytest.raises(ValueError, match="'child_q'.*'k' dims"):
        check_search_stats(wrong)
    with pytest.raises(ValueError, match="missing \\['fallback'\\]"):
        values = {k: v for k, v in stats.items() if k != "fallback"}
        search_stats(4, "cpu", **values)
    with pytest.raises(ValueError, match="unknown \\['extra'\\]"):
        search_stats(4, "cpu", **dict(stats.items()), extra=torch.zeros(4))


def test_empty_search_stats_are_the_required_fields():
    stats = empty_search_stats(2, 3, (4,), "cpu")
    required = [f.name for f in FIELDS if not f.optional]
    assert list(stats.keys()) == required
    for f in FIELDS:
        if not f.optional:
            assert stats[f.name].dtype == f.dtype
    assert stats["chosen"].tolist() == [-1, -1] and not stats["fallback"].any()
    names = [f.name for f in dataclasses.fields(SearchStats)]
    assert names == [f.name for f in FIELDS]


def test_the_readers_take_their_keys_from_search_stats():
    # search_records: one record per searched step, the root and child numbers named by
    # the SearchStats fields
    T, k = 3, 2
    stats = empty_search_stats(T, k, (2,), "cpu")
    stats["expansions"] = torch.ones(T, dtype=torch.long)
    stats["chosen"] = torch.zeros(T, dtype=torch.long)
    trajectory = TensorDict(
        {
            "action": torch.zeros(T, 2),
            "reasoner": {
                "searched": torch.tensor([True, False, True]),
                "proposal": torch.zeros(T, 2),
                "decision": torch.arange(T),
                "search": stats,
            },
        },
        batch_size=[T],
    )
    records = search_records(trajectory)
    assert [r["step"] for r in records] == [0, 2]
    fixed = ["step", "decision", "vla_action", "search_action", "executed_action", "children"]
    assert list(records[0]) == fixed + [f.record for f in ROOT_FIELDS]
    # the optional child fields only where the planner wrote them
    written = [f.record for f in CHILD_FIELDS if not f.optional]
    assert list(records[0]["children"][0]) == ["index"] + written
    assert isinstance(records[0]["fallback"], bool) and isinstance(records[0]["chosen"], int)
    # the MCAP schema of /search names the same fields
    properties = _SEARCH_SCHEMA["properties"]
    assert all(f.record in properties for f in ROOT_FIELDS)
    child = properties["children"]["items"]["properties"]
    assert list(child) == ["index"] + [f.record for f in CHILD_FIELDS]


def test_the_reasoner_runs_each_planner_through_the_contract():
    env = PointMassEnv(TASK, render=False, return_sim_state=True)
    for name in ("paper", "horizon", "cem"):
        planner = build(name)
        reasoner = VLAReasoner(PointMassExpert(TASK), config=ReasonerConfig(), planner=planner)
        rollout = env.rollout(3, reasoner)
        check_search_stats(rollout["reasoner", "search"], action_shape=(2,))
        assert rollout["reasoner", "searched"].any()


#: functions over the limit that are still to be split along their steps (remove each
#: once split; the test below fails when one no longer needs its place here)
PENDING_SPLITS: set[str] = {
    "trainers/collect.py:collect",
}
#: a function holds one step of one concept: longer ones hide several
MAX_FUNCTION_LINES = 80


def function_lines() -> dict[str, int]:
    """``module:function`` -> its lines, for every function of the library, the envs and
    the trainers."""
    import ast

    lines = {}
    for folder in ("vlar_torchrl", "envs", "trainers"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    name = f"{path.relative_to(ROOT).as_posix()}:{node.name}"
                    lines[name] = max(lines.get(name, 0), node.end_lineno - node.lineno + 1)
    return lines


def test_no_function_is_over_80_lines():
    long = {
        f: n
        for f, n in function_lines().items()
        if n > MAX_FUNCTION_LINES and f not in PENDING_SPLITS
    }
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (split them): {long}"


def test_the_pending_splits_are_still_pending():
    lines = function_lines()
    done = [f for f in PENDING_SPLITS if lines.get(f, 0) <= MAX_FUNCTION_LINES]
    assert not done, (
        f"{done} hold {MAX_FUNCTION_LINES} lines or fewer: remove them from PENDING_SPLITS"
    )
