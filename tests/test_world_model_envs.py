"""The world models as TorchRL envs (issue 18): ``check_env_specs`` and ``rollout`` with
no roots given, drawing initial states from the env's own reset (the simulator) or from
``initial_states`` (any model), seeded; reset with given roots is unchanged."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs
from vlar_torchrl.envs import make_env

from vlar_torchrl.world_models import (
    InitialStates,
    SimulatorWorldModel,
    StateEnsembleConfig,
    StateEnsembleWorldModel,
)

STATE = ("observation", "state")


def _env():
    return make_env("reach", render=False, return_sim_state=True)


def _real_starts(seeds):
    env = _env()
    starts = [env.reset(TensorDict({"episode_seed": torch.tensor([s])}, [])) for s in seeds]
    return torch.stack([s.exclude("language_instruction") for s in starts])


def test_the_simulator_world_model_is_a_torchrl_env_with_the_envs_own_reset():
    model = SimulatorWorldModel(_env())
    check_env_specs(model)
    rollout = model.rollout(5)
    assert rollout.batch_size == (5,) and rollout["next", "sim_state"].shape == (5, 512)
    assert rollout["language_instruction"][0] == "Reach a goal position"
    # the steps are the env's: the states move
    assert not torch.equal(rollout["observation", "state"][0], rollout["next", STATE][-1])
    # seeded: the same seed, the same first states; the episode seeds name the layouts
    model.set_seed(3)
    first = model.reset()
    model.set_seed(3)
    assert torch.equal(model.reset()["sim_state"], first["sim_state"])
    real = _real_starts([4, 9])
    drawn = model.reset(TensorDict({"episode_seed": torch.tensor([[4], [9]])}, [2]))
    assert torch.equal(drawn["sim_state"], real["sim_state"])
    assert torch.equal(drawn[STATE], real[STATE])


def test_given_roots_are_restored_as_before_whatever_the_source():
    real = _real_starts([2, 5])
    roots = real.select("sim_state")
    plain = SimulatorWorldModel(_env())
    sourced = SimulatorWorldModel(_env(), initial_states=_real_starts([7]).select("sim_state"))
    for model in (plain, sourced):
        out = model.reset(roots.clone())
        assert torch.equal(out["sim_state"], real["sim_state"])
        assert torch.equal(out[STATE], real[STATE])
        # roots without the instruction get none added (as before)
        assert "language_instruction" not in out.keys()
    before = sourced.initial_states.generator.get_state()
    sourced.reset(roots.clone())
    assert torch.equal(sourced.initial_states.generator.get_state(), before)  # nothing drawn


def test_the_simulator_draws_from_its_initial_states():
    starts = _real_starts([11, 12, 13])
    model = SimulatorWorldModel(_env(), initial_states=starts.select("sim_state"))
    check_env_specs(model)
    out = model.reset(TensorDict({}, [4]))
    assert out.batch_size == (4,)
    for row in out["sim_state"]:  # each drawn root is one of the given states
        assert any(torch.equal(row, s) for s in starts["sim_state"])
    assert model.rollout(5).batch_size == (5,)


def _ensemble(**kw):
    torch.manual_seed(0)
    return StateEnsembleWorldModel(StateEnsembleConfig(members=2, hidden=16), **kw)


def test_the_state_ensemble_is_a_torchrl_env_given_initial_states():
    states = TensorDict({STATE: torch.randn(6, 39)}, [6])
    with pytest.raises(KeyError, match="initial_states="):
        _ensemble().reset()
    model = _ensemble(initial_states=states)
    check_env_specs(model)
    rollout = model.rollout(5, break_when_any_done=False)
    assert rollout.batch_size == (5,) and rollout["next", STATE].shape == (5, 39)
    assert any(torch.equal(rollout[STATE][0], s) for s in states[STATE])
    # set_seed reseeds the draw
    model.set_seed(1)
    a = model.reset(TensorDict({}, [8]))[STATE]
    model.set_seed(1)
    assert torch.equal(model.reset(TensorDict({}, [8]))[STATE], a)
    # given roots: exactly as before, whatever the source
    roots = TensorDict({STATE: torch.randn(3, 39)}, [3])
    for m in (_ensemble(), model):
        out = m.reset(roots.clone())
        assert torch.equal(out[STATE], roots[STATE])
        assert set(out.keys(True, True)) == {
            STATE,
            ("observation", "state_std"),
            "success",
            "success_probability",
            "done",
            "terminated",
        }
    # a loaded model gets its source afterwards; a source without the state is refused
    assert _ensemble().set_initial_states(states).reset().batch_size == ()
    with pytest.raises(KeyError, match="hold no"):
        _ensemble(initial_states=TensorDict({"x": torch.zeros(2)}, [2])).reset()
    with pytest.raises(ValueError, match=r"batch size \[N\]"):
        InitialStates(TensorDict({STATE: torch.zeros(2, 3, 39)}, [2, 3]))
