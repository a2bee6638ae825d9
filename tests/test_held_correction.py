"""The held-correction policy: the horizon search's branches, collected in the simulator."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from vlar_torchrl.policies.held_correction import HeldCorrection
from vlar_torchrl.policies.registry import check_policy_args, load_policy_factory


def _constant(value: float = 0.0) -> TensorDictModule:
    return TensorDictModule(
        lambda s: torch.full((*s.shape[:-1], 4), value),
        in_keys=[("observation", "state")],
        out_keys=["action"],
    )


def _inputs(seeds, steps) -> TensorDict:
    n = len(seeds)
    return TensorDict(
        {
            ("observation", "state"): torch.zeros(n, 39),
            "episode_seed": torch.tensor(seeds).reshape(n, 1),
            "step_count": torch.tensor(steps).reshape(n, 1),
        },
        batch_size=[n],
    )


def test_corrections_are_held_for_hold_steps_of_every_period_at_the_scale():
    policy = HeldCorrection(_constant(), scale=0.4, hold=3, period=5, rate=1.0, dims=(0, 2))
    a = policy(_inputs([11] * 10, list(range(10))))["action"]
    norms = a.norm(dim=-1)
    on = torch.tensor([1, 1, 1, 0, 0, 1, 1, 1, 0, 0], dtype=torch.bool)
    assert torch.allclose(norms[on], torch.full((6,), 0.4), atol=1e-6)
    assert (norms[~on] == 0).all() and (a[:, [1, 3]] == 0).all()
    assert torch.equal(a[0], a[2]) and not torch.equal(a[0], a[5])  # one draw per period


def test_rate_sets_the_share_of_corrected_periods_and_zero_is_the_policy_alone():
    steps = [0] * 2000
    half = HeldCorrection(_constant(), rate=0.5)(_inputs(list(range(2000)), steps))["action"]
    share = (half.norm(dim=-1) > 0).float().mean().item()
    assert 0.45 < share < 0.55
    none = HeldCorrection(_constant(0.2), rate=0.0)(_inputs([3, 4], [0, 1]))["action"]
    assert torch.equal(none, torch.full((2, 4), 0.2))


def test_corrections_depend_on_episode_and_seed_not_on_the_batch():
    policy = HeldCorrection(_constant(), rate=1.0, seed=5)
    batch = policy(_inputs([1, 2, 3], [0, 0, 0]))["action"]
    alone = policy(_inputs([2], [0]))["action"]
    assert torch.equal(batch[1:2], alone) and not torch.equal(batch[0], batch[1])
    other = HeldCorrection(_constant(), rate=1.0, seed=6)(_inputs([2], [0]))["action"]
    assert not torch.equal(other, alone)


def test_the_corrected_action_is_clipped_to_the_bounds():
    a = HeldCorrection(_constant(0.95), scale=2.0, rate=1.0)(_inputs([1], [0]))["action"]
    assert a.max() <= 1.0 and a.min() >= -1.0 and (a[:, :3] != 0.95).any()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"scale": float("nan")}, "scale"),
        ({"hold": 9, "period": 8}, "hold <= period"),
        ({"rate": 1.5}, "rate"),
        ({"dims": ()}, "dims"),
    ],
)
def test_bad_options_raise_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        HeldCorrection(_constant(), **kwargs)


def test_missing_keys_name_the_key_and_the_env_that_writes_them():
    td = _inputs([1], [0]).exclude("step_count")
    with pytest.raises(KeyError, match="step_count.*MetaWorldEnv"):
        HeldCorrection(_constant())(td)


def test_the_registered_factory_checks_both_policies_options_and_runs_in_metaworld():
    from vlar_torchrl.envs import make_env

    factory = load_policy_factory("held-correction")
    with pytest.raises(ValueError, match="needs 'policy'"):
        check_policy_args(factory, {"scale": 0.5}, "held-correction")
    with pytest.raises(ValueError, match="unknown option 'noise' of policy 'expert'"):
        check_policy_args(factory, {"policy": "expert", "policy_args": {"noise": 1}}, "x")
    with pytest.raises(ValueError, match="unknown option 'scal'"):
        check_policy_args(factory, {"policy": "expert", "scal": 0.5}, "held-correction")
    assert factory.env_requirements({"policy": "lerobot"}) == {"render": True}
    env = make_env("reach", render=False)
    expert = load_policy_factory("expert")("reach-v3", env)
    corrected = factory("reach-v3", env, policy="expert", rate=1.0, hold=4, period=8)
    env.set_seed(0)
    td = env.rollout(8, corrected)
    plain = expert(td.exclude("action").clone())["action"]
    diff = (td["action"] - plain).norm(dim=-1)
    assert (diff[:4] > 0).all() and torch.allclose(diff[4:], torch.zeros(4))
