import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env

from vlar_torchrl.evaluation import EvalConfig, evaluate
from vlar_torchrl.evaluation.episodes import run_episodes
from vlar_torchrl.policies import DriftingExpert, ScriptedExpert, load_policy_factory
from vlar_torchrl.policies.drifting import (
    DEFAULT_DRIFT,
    DEFAULT_NOISE_STD,
    DEFAULT_POSITION_DRIFT,
    DRIFT_DISTRIBUTIONS,
)

STATE = ("observation", "state")
# every knob on: action and position drift, rotating, gripper drift, noise, gain
ALL_ON = dict(
    drift=0.2,
    noise_std=0.1,
    position_drift=0.03,
    drift_period=80,
    gripper_drift=0.3,
    gain=0.8,
)


def _episodes(policy, task, seeds, max_steps=60, **env_kw):
    env = make_batched_env(task, len(seeds), render=False, max_steps=max_steps, **env_kw)
    try:
        return run_episodes(env, policy, seeds, max_steps)
    finally:
        env.close()


def _expert_actions(task, trajectory):
    """The plain expert's actions on a trajectory's states."""
    td = TensorDict({STATE: trajectory.get(STATE).clone()}, batch_size=[])
    return ScriptedExpert(task)(td).get("action")


def test_same_seed_same_actions_and_another_seed_differs():
    (a,) = _episodes(DriftingExpert("push", seed=3, **ALL_ON), "push", [5])
    (b,) = _episodes(DriftingExpert("push", seed=3, **ALL_ON), "push", [5])
    (c,) = _episodes(DriftingExpert("push", seed=4, **ALL_ON), "push", [5])
    assert torch.equal(a["action"], b["action"])
    assert torch.equal(a[STATE], b[STATE])
    n = min(a.shape[0], c.shape[0])
    assert not torch.allclose(a["action"][:n], c["action"][:n], atol=1e-3)


def test_actions_do_not_depend_on_batching():
    policy = DriftingExpert("push", seed=1, **ALL_ON)
    batched = _episodes(policy, "push", [5, 6])
    single = [_episodes(policy, "push", [s])[0] for s in (5, 6)]
    for b, s in zip(batched, single):
        assert b.shape == s.shape
        assert torch.equal(b["action"], s["action"])
        assert torch.equal(b[STATE], s[STATE])
    # the two episodes of the batch drift differently
    assert not np.allclose(policy.drift_at(5), policy.drift_at(6))


def test_drift_is_constant_within_an_episode_and_differs_across_episodes():
    policy = DriftingExpert("reach", drift=0.3, noise_std=0.0, position_drift=0.0)
    seeds = [1, 2, 3]
    trajectories = _episodes(policy, "reach", seeds, max_steps=80, terminate_on_success=False)
    drifts = []
    for seed, traj in zip(seeds, trajectories):
        offset = traj["action"] - _expert_actions("reach", traj)
        inside = (traj["action"].abs() < 1).all(-1)  # not clipped
        assert inside.sum() > 40
        expected = torch.as_tensor(policy.drift_at(seed), dtype=torch.float32)
        torch.testing.assert_close(offset[inside], expected.expand(int(inside.sum()), 4))
        assert np.array_equal(policy.drift_at(seed, 0), policy.drift_at(seed, 499))
        drifts.append(policy.drift_at(seed))
    for i in range(len(drifts)):
        for j in range(i):
            assert np.linalg.norm(drifts[i] - drifts[j]) > 0.02
    # another policy seed gives another drift for the same layout
    other = DriftingExpert("reach", drift=0.3, noise_std=0.0, seed=1)
    assert np.linalg.norm(other.drift_at(1) - policy.drift_at(1)) > 0.02


def test_rotating_drift_keeps_its_norm_and_turns_once_per_period():
    policy = DriftingExpert("reach", drift=0.3, position_drift=0.05, drift_period=100)
    d = np.stack([policy.drift_at(7, t)[:3] for t in range(101)])
    p = np.stack([policy.position_drift_at(7, t) for t in range(101)])
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), np.linalg.norm(d[0]))
    np.testing.assert_allclose(d[100], d[0], atol=1e-12)
    np.testing.assert_allclose(d[50], -d[0], atol=1e-12)
    assert abs(d[25] @ d[0]) < 1e-9  # a quarter turn later: orthogonal
    np.testing.assert_allclose(p / 0.05, d / 0.3, atol=1e-12)  # the same direction
    assert "step_count" in policy.in_keys
    fixed = DriftingExpert("reach", drift=0.3, noise_std=0.0)
    assert "step_count" not in fixed.in_keys


def test_no_drift_no_noise_is_the_scripted_expert_exactly():
    plain = DriftingExpert("push", drift=0.0, noise_std=0.0, position_drift=0.0)
    assert plain.in_keys == [STATE]
    ours = _episodes(plain, "push", [0, 1], max_steps=100)
    theirs = _episodes(ScriptedExpert("push"), "push", [0, 1], max_steps=100)
    for a, b in zip(ours, theirs):
        assert torch.equal(a["action"], b["action"])


def test_mean_offset_from_the_expert_has_the_drift_magnitude():
    drift = 0.3
    policy = DriftingExpert(
        "reach", drift=drift, noise_std=0.1, position_drift=0.0, drift_dist="sphere"
    )
    seeds = [0, 4]
    trajectories = _episodes(policy, "reach", seeds, max_steps=150, terminate_on_success=False)
    for seed, traj in zip(seeds, trajectories):
        offset = traj["action"] - _expert_actions("reach", traj)
        inside = (traj["action"].abs() < 1).all(-1)
        assert inside.sum() > 100
        mean = offset[inside].mean(0).double().numpy()
        assert abs(np.linalg.norm(mean[:3]) - drift) < 0.03
        assert abs(mean[3]) < 0.03  # no gripper drift by default
        np.testing.assert_allclose(mean, policy.drift_at(seed), atol=0.03)


@pytest.mark.parametrize("dist", DRIFT_DISTRIBUTIONS)
def test_drift_and_position_drift_are_rms_norms_over_episodes(dist):
    policy = DriftingExpert(
        "reach", drift=0.3, position_drift=0.05, gripper_drift=0.2, drift_dist=dist
    )
    d = np.stack([policy.drift_at(s) for s in range(4000)])
    p = np.stack([policy.position_drift_at(s) for s in range(4000)])
    rms = lambda x: math.sqrt(float((x**2).sum(-1).mean()))  # noqa: E731
    assert abs(rms(d[:, :3]) / 0.3 - 1) < 0.05
    assert abs(rms(p) / 0.05 - 1) < 0.05
    assert abs(rms(d[:, 3:]) / 0.2 - 1) < 0.06
    assert np.linalg.norm(d[:, :3].mean(0)) < 0.03  # no preferred direction
    if dist == "sphere":
        np.testing.assert_allclose(np.linalg.norm(d[:, :3], axis=1), 0.3)


def test_position_drift_offsets_where_the_hand_settles():
    policy = DriftingExpert(
        "reach", drift=0.0, noise_std=0.0, position_drift=0.03, drift_dist="sphere"
    )
    seeds = [0, 1, 2]
    trajectories = _episodes(policy, "reach", seeds, max_steps=150, terminate_on_success=False)
    for seed, traj in zip(seeds, trajectories):
        state = traj["next", "observation", "state"][-1].double().numpy()
        hand_minus_goal = state[:3] - state[36:39]
        expected = policy.position_drift_at(seed)
        assert np.linalg.norm(hand_minus_goal) > 0.02
        assert np.linalg.norm(hand_minus_goal - expected) < 0.012


def test_forward_leaves_the_input_state_alone_and_checks_its_keys():
    policy = DriftingExpert("push")
    env = make_batched_env("push", 2, render=False)
    try:
        td = env.reset(TensorDict({"episode_seed": torch.tensor([[3], [4]])}, batch_size=[2]))
    finally:
        env.close()
    state = td[STATE].clone()
    out = policy(td.clone())
    assert torch.equal(out[STATE], state)
    assert out["action"].shape == (2, 4) and out["action"].abs().max() <= 1
    assert not torch.equal(out["action"], ScriptedExpert("push")(td.clone())["action"])
    with pytest.raises(KeyError, match="episode_seed"):
        policy(TensorDict({STATE: state}, batch_size=[2]))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"drift": -0.1}, "drift must be >= 0"),
        ({"drift": float("nan")}, "drift must be a finite number"),
        ({"noise_std": -1}, "noise_std must be >= 0"),
        ({"noise_std": float("nan")}, "noise_std must be a finite number"),
        ({"position_drift": float("inf")}, "position_drift must be a finite number"),
        ({"gripper_drift": -0.2}, "gripper_drift must be >= 0"),
        ({"gain": -1.0}, "gain must be >= 0"),
        ({"drift": "a lot"}, "drift must be a number"),
        ({"noise_std": True}, "noise_std must be a number"),
        ({"drift_dist": "uniform"}, "drift_dist must be one of"),
        ({"drift_period": 0}, "drift_period must be > 0"),
        ({"drift_period": -5}, "drift_period must be > 0"),
        ({"seed": -1}, "seed must be an integer >= 0"),
        ({"seed": 1.5}, "seed must be an integer >= 0"),
    ],
)
def test_bad_arguments_raise_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DriftingExpert("reach", **kwargs)


def test_registered_and_runs_in_the_evaluation_runner(tmp_out):
    factory = load_policy_factory("drifting-expert")
    policy = factory("reach", None)
    assert isinstance(policy, DriftingExpert)
    assert (policy.drift, policy.noise_std, policy.position_drift) == (
        DEFAULT_DRIFT,
        DEFAULT_NOISE_STD,
        DEFAULT_POSITION_DRIFT,
    )
    assert factory("reach", None, drift=0.4, seed=2).drift == 0.4
    cfg = EvalConfig(
        policy="drifting-expert",
        policy_args='{"drift": 0.2, "position_drift": 0.02, "noise_std": 0.05}',
        suite="reach",
        episodes=2,
        num_envs=2,
        log_images=False,
        out=tmp_out,
        env=MetaWorldConfig(render=False, max_steps=60),
    )
    result = evaluate(cfg, progress=False)
    assert result["overall"]["episodes"] == 2
    assert 0 <= result["overall"]["success_rate"] <= 1
    saved = json.loads((tmp_out / "results.json").read_text())
    assert saved["config"]["policy"] == "drifting-expert"
    bad = EvalConfig(**{**cfg.__dict__, "policy_args": '{"drift": -1}', "out": tmp_out / "b"})
    with pytest.raises(ValueError, match="drift must be >= 0"):
        evaluate(bad, progress=False)
