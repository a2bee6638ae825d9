"""The horizon search: multi-step edges, leaves continued by the base, batching, options."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Categorical, Composite, Unbounded
from toy_world import PointMassWorld, distance_value
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env, make_env

from vlar_torchrl.policies import DriftingExpert
from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.reasoner import ReasonerConfig, VLAReasoner
from vlar_torchrl.search import MCTSConfig, MCTSPlanner
from vlar_torchrl.search.horizon import HorizonConfig, HorizonPlanner
from vlar_torchrl.search.imagine import imagine
from vlar_torchrl.values import OracleRewardValue
from vlar_torchrl.world_models import SimulatorWorldModel

GOAL = torch.tensor([0.5, 0.5])


def _reach_simulator(pool_size: int) -> SimulatorWorldModel:
    """Exact Meta-World reach branches, ending at success, as the reasoner's simulator."""
    return SimulatorWorldModel(
        lambda: make_env(
            "reach",
            render=False,
            return_sim_state=True,
            terminate_on_success=True,
            steps_after_success=0,
        ),
        pool_size=pool_size,
    )


def _biased_controller(bias=(0.3, -0.2), gain=0.5):
    """A base policy of the point mass that settles ``bias`` away from the goal."""
    target = GOAL + torch.tensor(bias)
    return TensorDictModule(
        lambda s: ((target - s) * gain).clamp(-1.0, 1.0),
        in_keys=[("observation", "state")],
        out_keys=["action"],
    )


def _toy_roots(states):
    states = torch.as_tensor(states, dtype=torch.float32)
    n = states.shape[0]
    return TensorDict(
        {
            ("observation", "state"): states,
            ("observation", "marker"): torch.zeros(n, 1),
            ("reasoner", "proposal"): torch.zeros(n, 2),
            ("reasoner", "rng_key"): torch.arange(n) + 11,
        },
        batch_size=[n],
    )


def _toy_planner(**options):
    world = PointMassWorld()
    config = HorizonConfig(
        **{"horizon": 3, "continuation": 4, "num_children": 6, "correction_dims": None, **options}
    )
    return HorizonPlanner(
        world, distance_value(), config, rollout_policy=_biased_controller()
    ), world


def test_search_corrects_a_biased_base_and_separates_its_children():
    # the toy's distance is its exact value: the exact gate (HorizonConfig.GATES)
    exact = {"min_improvement": 0.0, "value_weight": 1.0}
    planner, _ = _toy_planner(num_expansions=1, max_depth=1, scales=(0.2,), **exact)
    correction, stats = planner.search(_toy_roots([[0.0, 0.0]]))
    q = stats["child_q"][0]
    # siblings H + R = 7 steps ahead differ clearly (one-step edges differ by ~1e-3)
    assert float(q.max() - q.min()) > 0.05
    # the chosen correction points against the bias (0.3, -0.2) and beats no correction
    assert int(stats["chosen"][0]) != 0 and float(q.max()) > float(q[0])
    assert float(correction[0] @ torch.tensor([0.3, -0.2])) < 0
    assert torch.equal(stats["child_correction"][0, 0], torch.zeros(2))


def test_one_world_model_call_per_imagined_step_for_all_children():
    planner, world = _toy_planner(num_expansions=2, max_depth=2)
    planner.search(_toy_roots([[0.0, 0.0], [0.2, 0.1], [-0.3, 0.4]]))
    # 2 expansions x (H + R) = 14 steps, each one call over every root and child
    assert world.world_model.calls == 2 * (3 + 4)
    assert planner.world_model_steps_per_control_step == pytest.approx(2 * 6 * 7 / 3)


def test_batched_search_equals_each_root_alone():
    planner, _ = _toy_planner(num_expansions=3, max_depth=2)
    roots = _toy_roots([[0.0, 0.0], [0.2, 0.1], [-0.3, 0.4]])
    correction, stats = planner.search(roots)
    for i in range(3):
        alone, alone_stats = planner.search(roots[i : i + 1].clone())
        assert torch.equal(alone[0], correction[i])
        for key in ("child_q", "child_correction", "chosen", "world_model_steps"):
            assert torch.equal(alone_stats[key][0], stats[key][i]), key


def test_same_seed_same_search_and_seed_matters():
    planner, _ = _toy_planner()
    roots = _toy_roots([[0.0, 0.0]])
    a = planner.search(roots.clone())[1]["child_correction"]
    b = planner.search(roots.clone())[1]["child_correction"]
    assert torch.equal(a, b)
    other, _ = _toy_planner(seed=1)
    assert not torch.equal(other.search(roots.clone())[1]["child_correction"], a)


def test_previous_correction_is_child_one():
    planner, _ = _toy_planner(num_expansions=1)
    roots = _toy_roots([[0.0, 0.0]])
    roots["reasoner", "correction"] = torch.tensor([[-0.1, 0.05]])
    stats = planner.search(roots)[1]
    assert torch.equal(stats["child_correction"][0, 1], torch.tensor([-0.1, 0.05]))


def test_continuation_is_batched_and_equals_a_step_by_step_rollout():
    """imagine() over 3 rows (restored exact states) equals, bit for bit, the same policy
    stepped one env at a time from a fresh reset of the same layout."""
    task, seed, warmup, steps, held = "push", 5, 6, 9, 4
    base = DriftingExpert(task)
    cfg = MetaWorldConfig(
        render=False, return_sim_state=True, terminate_on_success=True, steps_after_success=0
    )

    def warmed_up_env():
        env = make_env(task, cfg)
        td = env.reset(TensorDict({"episode_seed": torch.tensor([seed])}, batch_size=[]))
        for _ in range(warmup):
            td = env.step(base(td))["next"]
        return env, td

    _, start = warmed_up_env()
    corrections = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0], [0.0, -0.4, 0.3, 0.0]])
    model = SimulatorWorldModel(lambda: make_env(task, cfg), pool_size=1)
    keys = [("observation", "state"), "sim_state", "episode_seed", "step_count", "success"]
    rows = start.select(*keys).unsqueeze(0).expand(3).clone()
    out = imagine(
        model,
        base,
        OracleRewardValue(),
        rows,
        steps,
        correction=corrections,
        correction_steps=held,
        record_at=held,
        low=-torch.ones(4),
        high=torch.ones(4),
    )
    for i in range(3):
        env, td = warmed_up_env()
        best = None
        for t in range(steps):
            action = base(td.clone())["action"]
            if t < held:
                action = (action + corrections[i]).clamp(-1.0, 1.0)
            td = env.step(td.set("action", action))["next"]
            value = OracleRewardValue()(td.select("reward", "success"))["state_value"].item()
            best = value if best is None else max(best, value)
            if t + 1 == held:
                assert torch.equal(out.recorded["sim_state"][i], td["sim_state"])
            if bool(td["done"]) or bool(td["success"]):
                break
        assert int(out.steps[i]) == t + 1
        assert out.score[i].item() == pytest.approx(1.0 if bool(td["success"]) else best, abs=0)


def test_reasoner_holds_the_correction_for_h_closed_loop_steps():
    env = make_batched_env("reach", 2, MetaWorldConfig(render=False, return_sim_state=True))
    base = DriftingExpert("reach")
    model = _reach_simulator(pool_size=2)
    config = HorizonConfig(horizon=3, continuation=2, num_children=3, num_expansions=1, max_depth=1)
    planner = HorizonPlanner(model, OracleRewardValue(), config, rollout_policy=base)
    reasoner = VLAReasoner(base, config=ReasonerConfig(alpha=0.25), planner=planner)
    torch.manual_seed(0)
    td = env.rollout(7, reasoner, break_when_any_done=False)
    searched = td["reasoner", "searched"]
    assert searched[:, [0, 3, 6]].all() and not searched[:, [1, 2, 4, 5]].any()
    correction = td["reasoner", "correction"]
    assert torch.equal(correction[:, 1], correction[:, 0])
    assert torch.equal(correction[:, 2], correction[:, 0])
    # eq. 1 with a_Reasoner = a_VLA + c: a = a_VLA + (1 - alpha) c, clipped
    expected = (td["reasoner", "proposal"] + 0.75 * correction).clamp(-1.0, 1.0)
    assert torch.equal(td["action"], expected)
    # alpha = 1 executes the base policy alone
    alone = VLAReasoner(base, config=ReasonerConfig(alpha=1.0), planner=planner)
    td = env.rollout(4, alone, break_when_any_done=False)
    assert torch.equal(td["action"], td["reasoner", "proposal"])


def test_paper_preset_is_algorithm_1_action_for_action(tmp_path):
    from vlar_torchrl.policies.simulated_reasoner import make_simulated_reasoner

    KDEPrior(
        torch.rand(300, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    ).save_pretrained(tmp_path / "prior")
    env = make_batched_env("reach", 1, MetaWorldConfig(render=False, return_sim_state=True))
    preset = make_simulated_reasoner("reach", env, prior=str(tmp_path / "prior"), planner="paper")
    assert isinstance(preset.planner, MCTSPlanner) and preset.planner.config == MCTSConfig()
    model = _reach_simulator(pool_size=1)
    direct = VLAReasoner(
        DriftingExpert("reach"),
        KDEPrior.from_pretrained(tmp_path / "prior"),
        model,
        OracleRewardValue(reward_scale=10.0),
        ReasonerConfig(),
    )
    reset = TensorDict({"episode_seed": torch.tensor([[3]])}, batch_size=[1])
    a = env.rollout(4, preset, tensordict=env.reset(reset.clone()), auto_reset=False)
    b = env.rollout(4, direct, tensordict=env.reset(reset.clone()), auto_reset=False)
    assert torch.equal(a["action"], b["action"])
    # options of Algorithm 1's tree without its name are refused, naming the fix (no
    # silent switch); "mcts" is no second name of the preset; no options: the horizon search
    tiny = {"num_samples": 16, "num_children": 4, "max_depth": 1}
    for options in (
        {"search": tiny},
        {"proposal": "gaussian"},
        {"planner": "horizon", "search": tiny},
    ):
        with pytest.raises(ValueError, match='"planner": "paper"'):
            make_simulated_reasoner("reach", env, prior=str(tmp_path / "prior"), **options)
    with pytest.raises(ValueError, match='got \'mcts\'.*"planner": "paper"'):
        make_simulated_reasoner("reach", env, planner="mcts")
    assert isinstance(make_simulated_reasoner("reach", env).planner, HorizonPlanner)


@pytest.mark.parametrize(
    "options, match",
    [
        ({"horizon": 0}, "horizon must be an integer >= 1"),
        ({"continuation": -1}, "continuation must be an integer >= 0"),
        ({"num_children": 0}, "num_children must be an integer >= 1"),
        ({"scales": (0.0,)}, "scales must be finite numbers > 0"),
        ({"correction_dims": (5,)}, "correction_dims"),
        ({"value_weight": 1.5}, r"value_weight must be a number in \[0, 1\]"),
    ],
)
def test_bad_options_name_the_option(options, match):
    with pytest.raises(ValueError, match=match):
        _toy_planner(**options)


def test_rollout_policy_must_read_what_the_world_model_produces():
    sees_images = TensorDictModule(
        lambda x: x[..., :2], in_keys=[("observation", "image")], out_keys=["action"]
    )
    with pytest.raises(ValueError, match=r"rollout policy reads \[\('observation', 'image'\)\]"):
        HorizonPlanner(
            PointMassWorld(),
            distance_value(),
            HorizonConfig(correction_dims=None),
            rollout_policy=sees_images,
        )


def _row_by_row_imagine(world_model, policy, value, start, steps, **kw):
    """imagine() written out as a plain loop over rows and steps: one row at a time, its
    state a fresh copy of the world model's prediction at each step."""
    from vlar_torchrl.search.imagine import ImaginedRollout

    correction, held = kw["correction"], kw["correction_steps"]
    record_at, low, high = kw["record_at"], kw["low"], kw["high"]
    results = []
    for i in range(start.shape[0]):
        td = start[i : i + 1].clone()
        values, ended, recorded, recorded_done = [], False, None, False
        for t in range(steps):
            action = policy(td.clone())["action"]
            if t < held:
                action = action + correction[i : i + 1]
            action = torch.maximum(torch.minimum(action, high), low)
            nxt = world_model.step(td.clone().set("action", action))["next"]
            values.append(value(nxt.clone())["state_value"].reshape(1))
            for key in td.keys(True, True):
                if key in nxt.keys(True, True):
                    td.set(key, nxt.get(key).clone())
            ended = bool(nxt["done"].any())
            if t + 1 == record_at:
                recorded, recorded_done = td.clone(), ended
            if ended:
                break
        if recorded is None:
            recorded, recorded_done = td.clone(), ended
        score = values[0]
        for v in values[1:]:
            score = torch.maximum(score, v)  # the best value along the branch
        results.append((score, ended, recorded, recorded_done, len(values)))
    score, done, recorded, recorded_done, taken = zip(*results)
    return ImaginedRollout(
        score=torch.cat(score),
        success=torch.zeros(len(results), dtype=torch.bool),
        done=torch.tensor(done),
        recorded=torch.cat(recorded),
        recorded_done=torch.tensor(recorded_done),
        steps=torch.tensor(taken),
        model_time_s=0.0,
        value_time_s=0.0,
    )


def test_optimized_search_equals_a_row_by_row_reference(monkeypatch):
    """Seeded: the batched search (rollouts of all roots and children at once, rows leaving
    the batch as they end) chooses the same correction, with the same child Q, bit for bit,
    as the same search whose rollouts are computed one row at a time by a plain loop."""
    import vlar_torchrl.search.horizon as horizon

    torch.manual_seed(0)
    world = PointMassWorld(done_within=0.15)  # corrections towards the goal end rollouts
    options = dict(num_expansions=4, max_depth=2, scales=(0.15, 0.3), seed=7)
    config = HorizonConfig(
        horizon=3, continuation=4, num_children=6, correction_dims=None, **options
    )
    planner = HorizonPlanner(world, distance_value(), config, rollout_policy=_biased_controller())
    roots = _toy_roots([[0.0, 0.0], [0.1, 0.6], [0.3, 0.45], [-0.3, 0.4], [0.2, 0.7]])
    roots["reasoner", "correction"] = torch.randn(5, 2) * 0.1
    correction, stats = planner.search(roots.clone())
    monkeypatch.setattr(horizon, "imagine", _row_by_row_imagine)
    ref_correction, ref_stats = planner.search(roots.clone())
    assert torch.equal(correction, ref_correction)
    for key in ("chosen", "child_q", "child_value", "child_count", "child_correction"):
        assert torch.equal(stats[key], ref_stats[key]), key
    assert torch.equal(stats["world_model_steps"], ref_stats["world_model_steps"])
    # rollouts ended at different steps (so rows left the batch), and the search chose
    full = config.num_expansions * config.num_children * (config.horizon + config.continuation)
    assert bool((stats["world_model_steps"] < full).any())
    assert bool((stats["chosen"] > 0).any())


class _DoneDynamics(TensorDictModule):
    """A point-mass step that writes ``"done"``; the other done flags and a zero reward
    follow from it."""

    def forward(self, td):
        td = super().forward(td)
        done = td.get("done")
        td.set("terminated", done.clone())
        td.set("truncated", torch.zeros_like(done))
        td.set("reward", torch.zeros(done.shape, dtype=torch.float32))
        return td


class _UnsureDynamics(_DoneDynamics):
    """The point mass, with a spread ``("observation", "state_std")`` = |s'| per dim, and
    done within 0.15 of the goal (so some rows end early)."""

    def __init__(self):
        super().__init__(
            lambda s, a: (s + a, (s + a).abs(), ((s + a - GOAL).norm(dim=-1, keepdim=True) < 0.15)),
            in_keys=[("observation", "state"), "action"],
            out_keys=[("observation", "state"), ("observation", "state_std"), "done"],
        )


class _UnsureWorld(PointMassWorld):
    def __init__(self):
        super().__init__()
        self.world_model = _UnsureDynamics()
        self.observation_spec = Composite(
            observation=Composite(
                state=Unbounded(shape=(2,)),
                state_std=Unbounded(shape=(2,)),
                marker=Unbounded(shape=(1,)),
            )
        )


def test_imagined_disagreement_is_the_mean_spread_along_each_rollout():
    world, base = _UnsureWorld(), _biased_controller()
    roots = _toy_roots([[0.0, 0.0], [0.45, 0.4], [0.2, 0.6]])
    corrections = torch.tensor([[0.3, 0.3], [0.0, 0.0], [-0.2, 0.1]])
    out = imagine(
        world,
        base,
        distance_value(),
        roots,
        7,
        correction=corrections,
        correction_steps=3,
        disagreement_key=("observation", "state_std"),
    )
    for i in range(3):
        s, spreads = roots[i]["observation", "state"], []
        for t in range(7):
            a = base(TensorDict({("observation", "state"): s}))["action"]
            s = s + (a + corrections[i] if t < 3 else a)
            spreads.append(s.abs().mean())
            if (s - GOAL).norm() < 0.15:
                break
        assert int(out.steps[i]) == len(spreads)
        assert out.disagreement[i].item() == pytest.approx(torch.stack(spreads).mean().item())
    assert out.steps.min() < 7 < out.steps.max() + 1  # a row ended early, one ran on
    no_key = imagine(world, base, distance_value(), roots, 7)
    assert no_key.disagreement is None


def test_a_base_that_reads_the_step_count_sees_it_advance_in_a_learned_world_model():
    """A learned world model predicts no step count; the drifting expert keys its drift by
    it, so each branch carries the root's count on, one per imagined step."""
    from vlar_torchrl.world_models import StateEnsembleConfig, StateEnsembleWorldModel

    seen = []

    def act(state, step):
        seen.append(step.reshape(-1).clone())
        return torch.zeros(*state.shape[:-1], 4)

    base = TensorDictModule(
        act, in_keys=[("observation", "state"), "step_count"], out_keys=["action"]
    )
    model = StateEnsembleWorldModel(StateEnsembleConfig(state_dim=39, action_dim=4))
    config = HorizonConfig(horizon=2, continuation=3, num_children=3, num_expansions=2, max_depth=2)
    planner = HorizonPlanner(model, distance_value(goal=(0.0,) * 39), config, rollout_policy=base)
    roots = TensorDict(
        {
            ("observation", "state"): torch.rand(2, 39),
            "step_count": torch.tensor([[7], [40]]),
            ("reasoner", "proposal"): torch.zeros(2, 4),
        },
        [2],
    )
    planner.search(roots)
    first = torch.stack(seen[:5])  # the root's expansion: [5 steps, 2 roots x 3 children]
    expected = torch.tensor([7, 40]).repeat_interleave(3)[None] + torch.arange(5)[:, None]
    assert torch.equal(first, expected)
    second = torch.stack(seen[5:10])  # a child's expansion starts H = 2 steps on
    assert torch.equal(second[0], torch.tensor([7, 40]).repeat_interleave(3) + 2)


class _SureDynamics(_DoneDynamics):
    """The point mass, with success within 0.15 of the goal and a success probability
    ``("success_probability")`` of ``1 - |s' - goal|``."""

    def __init__(self):
        def step(s, a):
            nxt = s + a
            dist = (nxt - GOAL).norm(dim=-1, keepdim=True)
            hit = dist < 0.15
            return nxt, hit, hit.clone(), 1.0 - dist

        super().__init__(
            step,
            in_keys=[("observation", "state"), "action"],
            out_keys=[("observation", "state"), "success", "done", "success_probability"],
        )


class _SureWorld(PointMassWorld):
    def __init__(self):
        super().__init__()
        self.world_model = _SureDynamics()
        self.observation_spec = Composite(
            observation=Composite(state=Unbounded(shape=(2,)), marker=Unbounded(shape=(1,))),
            success=Categorical(2, shape=(1,), dtype=torch.bool),
            success_probability=Unbounded(shape=(1,)),
        )


def test_imagine_scores_a_predicted_success_by_its_probability_where_asked():
    world, base = _SureWorld(), _biased_controller(bias=(0.05, -0.05), gain=0.9)
    roots = _toy_roots([[0.3, 0.3], [0.0, 0.9], [0.45, 0.55]])
    corrections = torch.tensor([[0.1, 0.1], [0.2, -0.2], [0.0, 0.0]])
    kwargs = dict(correction=corrections, correction_steps=2)
    binary = imagine(world, base, distance_value(), roots, 6, **kwargs)
    key = "success_probability"
    sure = imagine(world, base, distance_value(), roots, 6, success_probability_key=key, **kwargs)
    assert binary.success.all() and torch.equal(binary.success, sure.success)
    assert torch.equal(binary.score, torch.ones(3))
    for i in range(3):  # the probability at the step the branch ends on success
        s = roots[i]["observation", "state"]
        for t in range(6):
            a = base(TensorDict({("observation", "state"): s}))["action"]
            s = s + (a + corrections[i] if t < 2 else a)
            if (s - GOAL).norm() < 0.15:
                break
        assert int(sure.steps[i]) == t + 1
        assert sure.score[i].item() == pytest.approx(1.0 - (s - GOAL).norm().item())
    assert (sure.score < 1).all()
    # where the world model writes no probability (the simulator), a success keeps its 1
    unread = imagine(
        world, base, distance_value(), roots, 6, success_probability_key="p_unwritten", **kwargs
    )
    assert torch.equal(unread.score, binary.score)


def test_removed_options_are_read_at_their_value_and_refused_at_another():
    # a reasoner saved before they were removed names them at the values the search runs
    from vlar_torchrl.components import ReasonerPolicyArgs

    saved = {"source": "directions", "keep_previous": True, "success_margin": 0.0}
    _, horizon, _ = ReasonerPolicyArgs.from_dict({"horizon": {**saved, "horizon": 4}}).options()
    assert horizon == HorizonConfig(horizon=4)
    with pytest.raises(ValueError, match=r"'horizon.source' of .* was removed .* 'directions'"):
        ReasonerPolicyArgs.from_dict({"horizon": {"source": "kde"}})
