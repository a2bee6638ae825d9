"""The MCTS planner: eqs. 2 to 5 by hand, batching, seeds, deadline, fallback, chunks."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from toy_world import PointMassWorld, distance_value

from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.search import MCTSConfig, MCTSPlanner, Tree, phases

C = 1.0 / math.sqrt(2.0)


def _two_child_tree(log_prior, values):
    tree = Tree.allocate(TensorDict({}, batch_size=[1]), torch.zeros(1, 1), 2, 2)
    root = torch.zeros(1, dtype=torch.long)
    phases.write_children(
        tree,
        root,
        slot=1,
        action=torch.tensor([[[1.0], [2.0]]]),
        log_prior=torch.tensor([log_prior]),
        value=torch.tensor([values]),
        terminal=torch.zeros(1, 2, dtype=torch.bool),
    )
    phases.backup(tree, root)
    return tree


def test_two_level_tree_by_hand():
    # Root children: p = 1 and 3 -> prior counts k p / sum p = 0.5 and 1.5; v = 0.2, 0.6.
    tree = _two_child_tree([math.log(1.0), math.log(3.0)], [0.2, 0.6])
    n1, n2 = 0.5, 1.5
    assert tree.prior_count[0, 1:3].tolist() == pytest.approx([n1, n2])
    # eq. 4 at the root (no own value): count-weighted mean of its children
    assert tree.q[0, 0].item() == pytest.approx((n1 * 0.2 + n2 * 0.6) / (n1 + n2))
    # eq. 5: Q + c sqrt(ln N(parent) / (1 + N)), N(parent) = n1 + n2 = 2
    ucb1 = 0.2 + C * math.sqrt(math.log(2.0) / (1 + n1))
    ucb2 = 0.6 + C * math.sqrt(math.log(2.0) / (1 + n2))
    root = torch.zeros(1, dtype=torch.long)
    assert phases.ucb_scores(tree, root, C)[0].tolist() == pytest.approx([ucb1, ucb2])
    leaf = phases.descend(tree, root, C, torch.ones(1, dtype=torch.bool), max_depth=2)
    assert leaf.item() == 2  # ucb2 > ucb1
    assert tree.visits[0, 2].item() == 1.0
    # expand node 2 with two equally likely grandchildren of values 0.9 and 0.1
    phases.write_children(
        tree,
        leaf,
        slot=3,
        action=torch.tensor([[[3.0], [4.0]]]),
        log_prior=torch.zeros(1, 2),
        value=torch.tensor([[0.9, 0.1]]),
        terminal=torch.zeros(1, 2, dtype=torch.bool),
    )
    phases.backup(tree, leaf)
    n2v = n2 + 1.0  # prior count + one real visit
    q2 = (n2v * 0.6 + 1.0 * 0.9 + 1.0 * 0.1) / (n2v + 2.0)
    assert tree.q[0, 2].item() == pytest.approx(q2)
    assert tree.q[0, 0].item() == pytest.approx((n1 * 0.2 + n2v * q2) / (n1 + n2v))
    assert tree.depth[0, 3:5].tolist() == [2, 2] and tree.parent[0, 3:5].tolist() == [2, 2]
    assert phases.root_choice(tree, "q").item() == 1  # child index 1 = node 2


def test_selection_explores_and_root_rules_differ():
    # a low-value child with few prior visits wins eq. 5 when c is large, not when c = 0
    tree = _two_child_tree([math.log(1.0), math.log(9.0)], [0.4, 0.5])
    root = torch.zeros(1, dtype=torch.long)
    assert phases.select_child(tree, root, 0.0).item() == 2
    assert phases.select_child(tree, root, 5.0).item() == 1
    # Q prefers child 1 (node 2) here; most visited is node 1 after 3 real visits
    tree.visits[0, 1] += 3.0
    assert phases.root_choice(tree, "q").item() == 1
    assert phases.root_choice(tree, "visits").item() == 0


def test_prior_counts():
    lp = torch.log(torch.tensor([[1.0, 2.0, 5.0]]))
    assert phases.prior_counts(lp, "kde")[0].tolist() == pytest.approx([0.375, 0.75, 1.875])
    assert phases.prior_counts(lp, "uniform")[0].tolist() == [1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="visit_prior"):
        phases.prior_counts(lp, "counts")


def _prior(dim=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return KDEPrior(torch.rand(400, dim, generator=g) * 0.6 - 0.3)


def _roots(n=3, chunk=None):
    g = torch.Generator().manual_seed(1)
    state = torch.rand(n, 2, generator=g) - 0.5
    shape = (n, 2) if chunk is None else (n, chunk, 2)
    return TensorDict(
        {
            "observation": {"state": state, "marker": torch.arange(n).float().unsqueeze(-1)},
            ("reasoner", "proposal"): torch.zeros(shape),
            ("reasoner", "rng_key"): torch.tensor([11, 22, 33, 44, 55][:n]),
        },
        batch_size=[n],
    )


def _planner(world=None, **cfg):
    world = world or PointMassWorld()
    config = MCTSConfig(**{"num_samples": 64, "num_children": 4, "max_depth": 3, **cfg})
    dim = math.prod(world.action_spec.shape)
    return MCTSPlanner(world, distance_value(), config, prior=_prior(dim))


@pytest.mark.parametrize("mode", ["descent", "standard"])
def test_one_world_model_call_per_depth_and_tree_shape(mode):
    world = PointMassWorld()
    # (standard: max_depth 5 so no simulation can end on a leaf too deep to expand)
    extra = {"num_simulations": 5, "max_depth": 5} if mode == "standard" else {}
    planner = _planner(world, mode=mode, **extra)
    value_calls = []
    planner.value.register_forward_pre_hook(lambda m, args: value_calls.append(args[0].batch_size))
    action, stats = planner.search(_roots())
    expected = 3 if mode == "descent" else 5
    assert world.world_model.calls == expected
    assert value_calls == [torch.Size([3, 4])] * expected  # one batched call per expansion
    assert stats["expansions"].tolist() == [expected] * 3
    assert action.shape == (3, 2)
    # the returned action is the chosen root child's, the one with the highest Q
    chosen = stats["chosen"]
    assert torch.equal(chosen, stats["child_q"].argmax(-1))
    assert torch.equal(action, stats["child_action"][torch.arange(3), chosen])
    # the proposal is root child 0
    assert torch.equal(stats["child_action"][:, 0], torch.zeros(3, 2))


def test_descent_follows_one_path_and_standard_restarts_at_root():
    calls = {}
    for mode in ("descent", "standard"):
        planner = _planner(mode=mode, num_simulations=3)
        roots = _roots(1)
        captured = []
        original = phases.write_children

        def spy(tree, leaf, slot, captured=captured, original=original, **kw):
            captured.append(int(tree.depth[0, leaf[0]]))
            return original(tree, leaf, slot, **kw)

        phases.write_children = spy
        try:
            planner.search(roots)
        finally:
            phases.write_children = original
        calls[mode] = captured
    assert calls["descent"] == [0, 1, 2]  # each depth expands the child selected before
    assert calls["standard"][0] == 0 and all(d >= 1 for d in calls["standard"][1:])


def test_search_improves_on_a_bad_proposal():
    # the proposal moves away from the goal at (0.5, 0.5); the search must turn it round
    planner = _planner(max_depth=1)
    roots = _roots(1)
    roots["observation", "state"] = torch.tensor([[0.3, 0.3]])
    roots["reasoner", "proposal"] = torch.tensor([[-0.2, -0.2]])
    action, stats = planner.search(roots)
    before = (torch.tensor([0.1, 0.1]) - 0.5).norm()
    after = (torch.tensor([0.3, 0.3]) + action[0] - 0.5).norm()
    assert after < before
    assert stats["chosen"].item() != 0


def test_batched_search_equals_each_root_alone():
    planner = _planner(mode="standard", num_simulations=4)
    roots = _roots(3)
    action, stats = planner.search(roots)
    for b in range(3):
        a1, s1 = planner.search(roots[b : b + 1])
        assert torch.equal(a1[0], action[b])
        for key in ("child_action", "child_q", "child_count", "chosen"):
            assert torch.equal(s1[key][0], stats[key][b]), key


def test_same_seed_same_result_and_seed_matters():
    roots = _roots(3)
    a1, s1 = _planner(seed=3).search(roots)
    a2, s2 = _planner(seed=3).search(roots)
    a3, s3 = _planner(seed=4).search(roots)
    assert torch.equal(a1, a2) and torch.equal(s1["child_q"], s2["child_q"])
    assert not torch.equal(s1["child_action"], s3["child_action"])


def test_deadline_returns_best_so_far_or_the_proposal():
    roots = _roots(2)
    planner = _planner(time_budget_s=0.0)
    action, stats = planner.search(roots)
    assert stats["fallback"].all() and stats["expansions"].sum() == 0
    assert torch.equal(action, roots["reasoner", "proposal"])
    # a slow world model (50 ms a call) with a 120 ms budget: 2 or 3 of 5 depths
    slow = PointMassWorld(delay_s=0.05)
    planner = _planner(slow, max_depth=5, time_budget_s=0.12)
    action, stats = planner.search(roots)
    assert 1 <= slow.world_model.calls < 5
    assert stats["expansions"].tolist() == [slow.world_model.calls] * 2
    assert not stats["fallback"].any()
    assert stats["time_s"][0] < 0.12 + 0.05 + 0.05


def test_non_finite_world_model_falls_back_per_root():
    world = PointMassWorld(nan_rows=(1,))
    planner = _planner(world)
    roots = _roots(3)
    action, stats = planner.search(roots)
    assert stats["fallback"].tolist() == [False, True, False]
    assert torch.equal(action[1], roots["reasoner", "proposal"][1])
    assert stats["expansions"].tolist() == [3, 0, 3]
    assert torch.isfinite(action).all()


def test_chunk_mode_searches_whole_chunks():
    world = PointMassWorld(chunk_size=3)
    planner = _planner(world, max_depth=2)
    action, stats = planner.search(_roots(2, chunk=3))
    assert action.shape == (2, 3, 2)
    assert stats["child_action"].shape == (2, 4, 3, 2)
    with pytest.raises(ValueError, match="chunk_size"):
        MCTSPlanner(world, distance_value(), prior=_prior(2))


def test_module_interface_and_bad_input():
    planner = _planner()
    td = planner(_roots(2))
    assert td["reasoner", "action"].shape == (2, 2)
    assert td["reasoner", "search", "child_q"].shape == (2, 4)
    bad = _roots(2)
    del bad["observation", "state"]
    with pytest.raises(KeyError, match="observation"):
        planner(bad)
    bad = _roots(2)
    bad["reasoner", "proposal"] = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="proposal"):
        planner(bad)
    with pytest.raises(ValueError, match="num_children"):
        MCTSConfig(num_samples=4, num_children=8).validate()
    with pytest.raises(ValueError, match="mode"):
        MCTSConfig(mode="beam").validate()


def test_minmax_normalisation_lets_small_value_differences_decide():
    # values 1e-3 apart: eq. 5 as written follows the exploration bonus (the child with
    # the smaller prior count); normalised, the better value wins
    tree = _two_child_tree([math.log(1.0), math.log(3.0)], [0.101, 0.100])
    root = torch.zeros(1, dtype=torch.long)
    assert phases.select_child(tree, root, C, "none").item() == 1
    tree = _two_child_tree([math.log(3.0), math.log(1.0)], [0.101, 0.100])
    assert phases.select_child(tree, root, C, "none").item() == 2
    assert phases.select_child(tree, root, C, "minmax").item() == 1
    q = phases.normalized_q(tree, tree.q[:, 1:3])
    assert q[0].tolist() == pytest.approx([1.0, 0.0])


def test_standard_simulations_stop_at_max_depth():
    world = PointMassWorld()
    planner = _planner(world, mode="standard", num_simulations=4, max_depth=1)
    _, stats = planner.search(_roots(2))
    assert world.world_model.calls == 1  # only the root can be expanded
    assert stats["expansions"].tolist() == [1, 1]
    assert stats["child_visits"].sum(-1).tolist() == [3.0, 3.0]  # the other 3 simulations
