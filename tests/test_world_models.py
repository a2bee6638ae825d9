"""The simulator world model (exact Meta-World branches) and the oracle value."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from vlar_torchrl.envs import make_env

from vlar_torchrl.values import OracleRewardValue
from vlar_torchrl.world_models import SimulatorWorldModel


def _env(task="push", **kw):
    return make_env(task, render=False, return_sim_state=True, **kw)


def _roots(task, seeds, steps=3):
    """Real states a few steps into episodes of the given layouts."""
    env = _env(task)
    out = []
    for seed in seeds:
        td = env.reset(TensorDict({"episode_seed": torch.tensor([seed])}, []))
        for _ in range(steps):
            td = env.step(td.set("action", torch.tensor([0.3, -0.2, 0.1, 0.5])))["next"]
        out.append(td.exclude("reward", "done", "terminated", "truncated"))
    return torch.stack(out)


def _actions(b, k, seed=0):
    return torch.rand(b, k, 4, generator=torch.Generator().manual_seed(seed)) * 2 - 1


@pytest.mark.parametrize("pooled", [False, True])
def test_branches_equal_real_steps_bit_for_bit(pooled):
    roots = _roots("push", [1, 2, 3])
    model = SimulatorWorldModel((lambda: _env("push")) if pooled else _env("push"))
    td = roots.select("sim_state", "language_instruction").unsqueeze(1).expand(3, 4).clone()
    td["action"] = _actions(3, 4)
    out = model.step(td)["next"]
    assert out.batch_size == (3, 4)
    real = _env("push")
    for b in range(3):
        for j in range(4):
            ref = real.reset(TensorDict({"sim_state": roots[b]["sim_state"]}, []))
            ref = real.step(ref.set("action", td["action"][b, j]))["next"]
            for key in ("sim_state", ("observation", "state"), "reward", "success", "step_count"):
                assert torch.equal(out[b, j][key], ref[key]), (b, j, key)
    assert out["language_instruction"][0][0] == "Push the puck to a goal"
    if pooled:  # one env per scene: the three layouts each kept their own env
        assert len(model.world_model._pool) == 3


def test_chunks_reward_reduction_and_truncation():
    roots = _roots("reach", [5], steps=1)
    state = roots["sim_state"][0]
    chunk = torch.tensor([[0.5, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, 0.0], [0.0, 0.0, 0.5, 0.0]])
    real = _env("reach")
    ref = real.reset(TensorDict({"sim_state": state}, []))
    rewards = []
    for a in chunk:
        ref = real.step(ref.set("action", a))["next"]
        rewards.append(float(ref["reward"]))
    td = TensorDict({"sim_state": state[None, None], "action": chunk[None, None]}, [1, 1])
    summed = SimulatorWorldModel(_env("reach"), chunk_size=3)
    assert summed.action_spec.shape == (3, 4)
    out = summed.step(td.clone())["next"]
    assert torch.equal(out["sim_state"][0, 0], ref["sim_state"])
    assert out["reward"].item() == pytest.approx(sum(rewards), rel=1e-6)
    last = SimulatorWorldModel(_env("reach"), chunk_size=3, reward_reduction="last")
    assert last.step(td.clone())["next", "reward"].item() == pytest.approx(rewards[-1])
    # an env limited to 2 steps truncates the chunk after its first action (step 1 -> 2)
    short = SimulatorWorldModel(_env("reach", max_steps=2), chunk_size=3)
    out = short.step(td.clone())["next"]
    assert out["step_count"].item() == 2 and out["truncated"].all() and out["done"].all()


def test_done_rows_are_not_stepped_and_reset_restores():
    roots = _roots("reach", [7])
    model = SimulatorWorldModel(_env("reach"))
    td = roots.select("sim_state").unsqueeze(0).expand(1, 2).clone()
    td["action"] = _actions(1, 2)
    td["done"] = torch.tensor([[[True], [False]]])
    out = model.step(td)["next"]
    assert torch.equal(out["sim_state"][0, 0], roots["sim_state"][0])
    assert not torch.equal(out["sim_state"][0, 1], roots["sim_state"][0])
    assert out["done"][0, 0].item() and not out["done"][0, 1].item()
    back = model.reset(roots.select("sim_state"))
    assert torch.equal(back["observation", "state"], roots["observation", "state"])
    # no states given: new episodes of the env (tests/test_world_model_envs.py)
    assert model.reset(TensorDict({}, [1]))["sim_state"].shape == (1, 512)


def test_bad_input():
    with pytest.raises(ValueError, match="return_sim_state"):
        SimulatorWorldModel(make_env("reach", render=False))
    model = SimulatorWorldModel(_env("reach"))
    roots = _roots("reach", [1])
    td = TensorDict({"sim_state": roots["sim_state"], "action": torch.zeros(1, 3)}, [1])
    with pytest.raises(ValueError, match="chunk"):
        model.step(td)
    other = _roots("push", [1])
    td = TensorDict({"sim_state": other["sim_state"], "action": torch.zeros(1, 4)}, [1])
    with pytest.raises(ValueError, match="push-v3"):
        model.step(td)


def test_torchrl_cem_planner_drives_the_simulator():
    from torchrl.modules import CEMPlanner

    model = SimulatorWorldModel(_env("reach"))
    planner = CEMPlanner(model, planning_horizon=2, optim_steps=1, num_candidates=4, top_k=2)
    root = _roots("reach", [3])[0].select("sim_state", ("observation", "state"))
    action = planner(root.clone())["action"]
    assert action.shape == (4,) and torch.isfinite(action).all()


def test_oracle_value():
    value = OracleRewardValue(reward_scale=10.0)
    td = TensorDict(
        {
            "reward": torch.tensor([[2.5], [15.0], [-1.0], [3.0], [float("nan")]]),
            "success": torch.tensor([[False], [False], [False], [True], [False]]),
        },
        [5],
    )
    v = value(td)["state_value"].squeeze(-1)
    assert v[:4].tolist() == [0.25, 1.0, 0.0, 1.0]
    assert torch.isnan(v[4])  # left for the planner's non-finite fallback
    with pytest.raises(ValueError, match="reward_scale"):
        OracleRewardValue(reward_scale=0.0)
