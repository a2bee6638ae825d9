"""VLAReasoner: injection (eq. 1), sparse schedule, chunks, deadline, fallback, and the
TorchRL loops it must run in (rollout, Collector, MultiSyncCollector, the eval runner)."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from toy_world import PointMassWorld, distance_value
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env, make_env

from vlar_torchrl.policies import ScriptedExpert
from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.reasoner import ReasonerConfig, VLAReasoner
from vlar_torchrl.search import MCTSConfig
from vlar_torchrl.values import OracleRewardValue
from vlar_torchrl.world_models import SimulatorWorldModel

TINY = dict(num_samples=32, num_children=4, max_depth=1)


def _constant_policy(value, dim=2, key="action", chunk=None):
    shape = (dim,) if chunk is None else (chunk, dim)

    def act(state):
        return torch.full((*state.shape[:-1], *shape), float(value))

    return TensorDictModule(act, in_keys=[("observation", "state")], out_keys=[key])


def _toy_roots(n=2):
    return TensorDict(
        {"observation": {"state": torch.zeros(n, 2), "marker": torch.zeros(n, 1)}},
        batch_size=[n],
    )


def _toy_reasoner(points, alpha=0.5, world=None, value=None, **search):
    world = world or PointMassWorld()
    return VLAReasoner(
        _constant_policy(0.1),
        KDEPrior(points),
        world,
        value or distance_value(),
        ReasonerConfig(alpha=alpha, search=MCTSConfig(**{**TINY, **search})),
    )


def test_injection_is_eq_1_and_clipped():
    g = torch.Generator().manual_seed(0)
    reasoner = _toy_reasoner(torch.rand(200, 2, generator=g) * 0.8 - 0.4, alpha=0.3)
    td = reasoner(_toy_roots())
    stats = td["reasoner", "search"]
    best = stats["child_action"][torch.arange(2), stats["chosen"]]
    expected = 0.3 * torch.full((2, 2), 0.1) + 0.7 * best
    assert torch.allclose(td["action"], expected)
    assert torch.equal(td["reasoner", "proposal"], torch.full((2, 2), 0.1))
    assert td["reasoner", "searched"].all()
    # a prior whose actions lie far outside the bounds: the injected action is clipped
    far = torch.full((50, 2), 3.0) + 0.01 * torch.randn(50, 2, generator=g)
    td = _toy_reasoner(far, alpha=0.0, include_proposal=False)(_toy_roots())
    assert torch.equal(td["action"], torch.ones(2, 2))


def test_alpha_one_executes_the_base_policy():
    reasoner = _toy_reasoner(torch.rand(100, 2) - 0.5, alpha=1.0)
    assert torch.allclose(reasoner(_toy_roots())["action"], torch.full((2, 2), 0.1))


def test_deadline_and_non_finite_fall_back_to_the_base_action():
    reasoner = _toy_reasoner(torch.rand(100, 2) - 0.5, time_budget_s=0.0)
    td = reasoner(_toy_roots())
    assert td["reasoner", "search", "fallback"].all()
    assert torch.equal(td["action"], torch.full((2, 2), 0.1))
    nan_value = TensorDictModule(
        lambda s: torch.full((*s.shape[:-1], 1), float("nan")),
        in_keys=[("observation", "state")],
        out_keys=["state_value"],
    )
    td = _toy_reasoner(torch.rand(100, 2) - 0.5, value=nan_value, alpha=0.0)(_toy_roots())
    assert td["reasoner", "search", "fallback"].all()
    assert torch.equal(td["action"], torch.full((2, 2), 0.1))


def test_chunk_mode_executes_the_refined_chunk_in_order():
    world = PointMassWorld(chunk_size=3)
    reasoner = VLAReasoner(
        _constant_policy(0.1, key=("vla_action", "chunk"), chunk=3),
        KDEPrior(torch.rand(200, 6) * 0.4 - 0.2),
        world,
        distance_value(),
        ReasonerConfig(alpha=0.5, chunk_size=3, search=MCTSConfig(**TINY)),
    )
    td = _toy_roots(2)
    td["is_init"] = torch.ones(2, 1, dtype=torch.bool)
    actions, searched = [], []
    for step in range(7):
        td = reasoner(td)
        actions.append(td["action"].clone())
        searched.append(bool(td["reasoner", "searched"].all()))
        if step == 0:
            chunk = td["reasoner", "chunk"].clone()
        td = td.exclude("action")
        td["is_init"] = torch.zeros(2, 1, dtype=torch.bool)
    assert searched == [True, False, False, True, False, False, True]
    assert world.world_model.calls == 3  # one per chunk, depth 1
    for i in range(3):
        assert torch.equal(actions[i], chunk[:, i])
    assert td["reasoner", "decision"].tolist() == [3, 3]
    with pytest.raises(ValueError, match="chunk_size=3"):
        VLAReasoner(
            _constant_policy(0.1),
            KDEPrior(torch.rand(50, 2)),
            PointMassWorld(),
            distance_value(),
            ReasonerConfig(chunk_size=3),
        )


def _mw_reasoner(task="reach", **cfg):
    points = torch.rand(400, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    search = MCTSConfig(**{**TINY, **cfg.pop("search", {})})
    return VLAReasoner(
        ScriptedExpert(task, noise_std=0.3, seed=1),
        KDEPrior(points),
        SimulatorWorldModel(make_env(task, render=False, return_sim_state=True)),
        OracleRewardValue(),
        ReasonerConfig(search=search, **cfg),
    )


def _mw_env(n, max_steps=7):
    return make_batched_env(
        "reach", n, MetaWorldConfig(render=False, return_sim_state=True, max_steps=max_steps)
    )


def test_sparse_schedule_restarts_at_each_episode():
    env = _mw_env(2, max_steps=7)
    td = env.rollout(14, _mw_reasoner(search_every=3), break_when_any_done=False, auto_reset=True)
    steps = td["step_count"][0, :, 0].tolist()
    searched = td["reasoner", "searched"][0].tolist()
    assert steps == [0, 1, 2, 3, 4, 5, 6, 0, 1, 2, 3, 4, 5, 6]
    assert searched == [s % 3 == 0 for s in steps]
    assert td["reasoner", "decision"][0].tolist() == [s + 1 for s in steps]
    # where it did not search, the executed action is the base policy's
    idle = ~td["reasoner", "searched"]
    assert torch.equal(td["action"][idle], td["reasoner", "proposal"][idle])
    assert not torch.equal(
        td["action"][~idle], td["reasoner", "proposal"][~idle]
    )  # the search changed something


def _seeded_rollout(env, policy, seeds, steps):
    td = env.reset(TensorDict({"episode_seed": torch.tensor(seeds)[:, None]}, [len(seeds)]))
    return env.rollout(steps, policy, tensordict=td, auto_reset=False, break_when_any_done=False)


def test_same_seed_same_actions_and_batch_invariance():
    batched = _seeded_rollout(_mw_env(2, 20), _mw_reasoner(search={"seed": 5}), [3, 4], 6)
    again = _seeded_rollout(_mw_env(2, 20), _mw_reasoner(search={"seed": 5}), [3, 4], 6)
    assert torch.equal(batched["action"], again["action"])
    for b, seed in enumerate([3, 4]):
        alone = _seeded_rollout(_mw_env(1, 20), _mw_reasoner(search={"seed": 5}), [seed], 6)
        assert torch.equal(alone["action"][0], batched["action"][b])
    other = _seeded_rollout(_mw_env(2, 20), _mw_reasoner(search={"seed": 6}), [3, 4], 6)
    assert not torch.equal(other["action"], batched["action"])


def test_runs_in_collector_and_multisync_collector():
    from torchrl.collectors import Collector, MultiSyncCollector

    collector = Collector(_mw_env(2, 5), _mw_reasoner(), frames_per_batch=8, total_frames=8)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["reasoner", "searched"].all()
    assert batch["reasoner", "search", "expansions"].eq(1).all()

    multi = MultiSyncCollector(
        [_mw_env_factory, _mw_env_factory],
        policy_factory=_mw_reasoner,
        frames_per_batch=8,
        total_frames=8,
    )
    try:
        batch = next(iter(multi))
    finally:
        multi.shutdown()
    assert batch.numel() == 8
    assert batch["reasoner", "searched"].all()


def _mw_env_factory():
    return _mw_env(1, 5)


def test_reasoner_in_the_evaluation_runner(tmp_path):
    from vlar_torchrl.evaluation import EvalConfig, evaluate

    prior = tmp_path / "prior"
    KDEPrior(torch.rand(300, 4) * 2 - 1).save_pretrained(prior)
    cfg = EvalConfig(
        policy="reasoner",
        policy_args=json.dumps(
            {
                "prior": str(prior),
                "base": "expert",
                "base_args": {"noise_std": 0.2},
                "planner": "paper",
                "search": TINY,
            }
        ),
        suite="reach",
        episodes=2,
        num_envs=2,
        log_images=False,
        out=tmp_path / "eval",
        env=MetaWorldConfig(render=False, max_steps=30),
    )
    result = evaluate(cfg, progress=False)
    assert result["overall"]["episodes"] == 2
    saved = json.loads((tmp_path / "eval" / "config.json").read_text())
    assert saved["policy"] == "reasoner"
    # the runner switched on the exact states the reasoner's world model needs
    assert result["env_used"]["return_sim_state"] and not saved["env"]["return_sim_state"]
    assert result["overall"]["episodes"] == 2


def test_reasoner_factory_needs_exact_states(tmp_path):
    from vlar_torchrl.policies.simulated_reasoner import make_simulated_reasoner

    env = make_batched_env("reach", 1, MetaWorldConfig(render=False))
    with pytest.raises(ValueError, match="return_sim_state"):
        make_simulated_reasoner("reach", env, prior=str(tmp_path))
    env = make_batched_env("reach", 1, MetaWorldConfig(render=False, return_sim_state=True))
    with pytest.raises(FileNotFoundError, match="vlar train prior"):
        make_simulated_reasoner("reach", env, prior=str(tmp_path))


def test_reasoner_factory_with_a_learned_value(tmp_path):
    from vlar_torchrl.policies.simulated_reasoner import make_simulated_reasoner
    from vlar_torchrl.values import ProgressValue, ProgressValueConfig

    KDEPrior(torch.rand(300, 4) * 2 - 1).save_pretrained(tmp_path / "prior")
    ProgressValue(ProgressValueConfig(input="state")).save_pretrained(tmp_path / "value")
    env = _mw_env(2, 5)
    prior, value = str(tmp_path / "prior"), str(tmp_path / "value")
    policy = make_simulated_reasoner(
        "reach", env, prior=prior, value=value, planner="paper", search=TINY
    )
    assert isinstance(policy.planner.value, ProgressValue)
    td = env.rollout(3, policy, break_when_any_done=False)
    values = td["reasoner", "search", "child_value"]
    assert values.shape == (2, 3, 4) and ((values > 0) & (values < 1)).all()


def test_reasoner_eval_logs_its_searches_on_worker_processes(tmp_path):
    """An evaluation of the reasoner on the process backend logs every search, with the
    simulator's imagined frames, and `vlar inspect` reads them back."""
    from PIL import Image

    from vlar_torchrl.evaluation import EvalConfig, evaluate, read_episodes
    from vlar_torchrl.evaluation.inspect_run import export_strip, inspect_mcap
    from vlar_torchrl.evaluation.mcap_log import iter_complete_messages

    prior = tmp_path / "prior"
    KDEPrior(torch.rand(300, 4) * 2 - 1).save_pretrained(prior)
    args = {"prior": str(prior), "base": "expert", "planner": "paper", "search": TINY}
    args["imagine_frames"] = True
    cfg = EvalConfig(
        policy="reasoner",
        policy_args=json.dumps({**args, "search_every": 2}),
        suite="reach",
        episodes=2,
        num_envs=1,
        backend="process",
        workers=2,
        out=tmp_path / "eval",
        env=MetaWorldConfig(image_size=32, max_steps=12),
    )
    evaluate(cfg, progress=False)
    counts = {}
    for topic, _ in iter_complete_messages(tmp_path / "eval" / "eval.mcap"):
        counts[topic] = counts.get(topic, 0) + 1
    steps = sum(e["length"] for e in read_episodes(tmp_path / "eval" / "eval.mcap"))
    assert counts["/step"] == steps == 24
    assert counts["/search"] == counts["/search/imagined"] == 12  # every 2nd step, searched
    summary = inspect_mcap(tmp_path / "eval")
    assert summary["search"]["searches"] == 12 and summary["episodes"] == 2
    strip = export_strip(tmp_path / "eval", "reach-v3/1", tmp_path / "strip.png", every=2)
    assert Image.open(strip).size[0] > 2 * 32
