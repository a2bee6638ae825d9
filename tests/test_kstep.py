"""The k-step evaluation of world models on a toy model whose error is known."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from vlar_torchrl.world_models.kstep import kstep_errors, spearman

STATE, STD = ("observation", "state"), ("observation", "state_std")
DRIFT = 0.1  # the real world adds this to every state dim each step; the model does not


class _Shift(TensorDictModuleBase):
    """Predicts s + a, and a spread that grows with the step count."""

    in_keys = [STATE, "action", STD]
    out_keys = [STATE, STD, "reward", "done"]

    def forward(self, td):
        td.set(STATE, td.get(STATE) + td.get("action"))
        td.set(STD, td.get(STD) + 1.0)
        td.set("reward", torch.zeros(*td.batch_size, 1))
        return td.set("done", torch.zeros(*td.batch_size, 1, dtype=torch.bool))


class _ShiftModel(ModelBasedEnvBase):
    def __init__(self):
        super().__init__(_Shift(), batch_size=torch.Size([]))
        self.observation_spec = Composite(
            observation=Composite(state=Unbounded(shape=(3,)), state_std=Unbounded(shape=(3,)))
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(3,))
        self.reward_spec = Unbounded(shape=(1,))

    def _reset(self, tensordict=None, **kwargs):
        out = tensordict.select(STATE).clone()
        out.set(STD, torch.zeros_like(out.get(STATE)))
        return out.update(self.full_done_spec.zero(tensordict.batch_size))


def _trajectories(n=4, t=12, seed=0):
    gen = torch.Generator().manual_seed(seed)
    actions = torch.rand(n, t, 3, generator=gen) * 0.2 - 0.1
    states = torch.zeros(n, t, 3)
    states[:, 0] = torch.randn(n, 3, generator=gen)
    for s in range(1, t):
        states[:, s] = states[:, s - 1] + actions[:, s - 1] + DRIFT
    return TensorDict({STATE: states, "action": actions}, [n, t]), states, actions


def test_kstep_error_of_a_model_that_misses_a_known_drift():
    trajectories, states, actions = _trajectories()
    rows = kstep_errors(_ShiftModel(), trajectories, ks=(1, 3, 8))
    for k, row in rows.items():
        # k steps without the drift: the error is (k * drift)^2 in every dim
        assert row["mse"] == pytest.approx((k * DRIFT) ** 2, rel=1e-5)
        # copying the start misses the k actions as well as the drift
        copy = torch.stack(
            [((states[:, s] - states[:, s + k]) ** 2).mean(-1) for s in range(12 - 8)], 1
        )
        assert row["copy_last_mse"] == pytest.approx(float(copy.double().mean()), rel=1e-5)
        assert row["starts"] == 4 * (12 - 8)
        assert row["spread"] == pytest.approx(float(k))
    # lengths cut the starts; a too short set is refused, naming why
    short = kstep_errors(_ShiftModel(), trajectories, ks=(2,), lengths=torch.tensor([12, 5, 5, 5]))
    assert short[2]["starts"] == 10 + 3 * 3
    with pytest.raises(ValueError, match="too short"):
        kstep_errors(_ShiftModel(), trajectories, ks=(12,))
    with pytest.raises(KeyError, match="action"):
        kstep_errors(_ShiftModel(), trajectories.exclude("action"), ks=(1,))


def test_spearman():
    assert spearman(torch.arange(5.0), torch.arange(5.0) ** 2) == pytest.approx(1.0)
    assert spearman(torch.arange(5.0), -torch.arange(5.0)) == pytest.approx(-1.0)
    assert spearman(torch.tensor([1.0, 1.0, 2.0]), torch.tensor([1.0, 2.0, 3.0])) == pytest.approx(
        0.8660254, rel=1e-6
    )


class _ShiftWithSuccess(_Shift):
    """The shift model, saying success wherever the first state dim passes 1."""

    out_keys = _Shift.out_keys + ["success"]

    def forward(self, td):
        td = super().forward(td)
        return td.set("success", td.get(STATE)[..., :1] > 1.0)


class _SuccessModel(_ShiftModel):
    def __init__(self):
        super().__init__()
        self.world_model = _ShiftWithSuccess()
        self.observation_spec["success"] = Categorical(2, shape=(1,), dtype=torch.bool)


def test_success_agreement_counts_what_the_model_said_against_what_happened():
    # one episode climbs past 1 in dim 0 (really: drift 0.1 per step), one stays below
    n, t = 2, 10
    states = torch.zeros(n, t, 3)
    states[0, :, 0] = torch.arange(t) * DRIFT + 0.55  # passes 1 after step 4 (state 5)
    states[1, :, 0] = -5.0
    actions = torch.zeros(n, t, 3)
    actions[1, :, 0] = 1.0  # the model thinks episode 1 climbs by 1 per step: it never does
    real = states[..., 0] > 1.0
    success = torch.zeros(n, t, dtype=torch.bool)
    success[:, :-1] = real[:, 1:]  # the success after each step's action
    trajectories = TensorDict({STATE: states, "action": actions, "success": success}, [n, t])
    rows = kstep_errors(_SuccessModel(), trajectories, ks=(1, 3))
    # starts 0..6 of each episode; within 3 steps episode 0 really succeeds from starts 2..6
    # (5 of 7); the model (no drift, no action) keeps the start state, past 1 from start 5
    # on (2 of them); episode 1 never really succeeds, and the model (+1 per step from -5)
    # does not reach 1 within 3 steps either
    three = rows[3]["success"]
    assert three["real"] == pytest.approx(5 / 14) and three["predicted"] == pytest.approx(2 / 14)
    assert three["recall"] == pytest.approx(2 / 5) and three["precision"] == 1.0
    assert three["agreement"] == pytest.approx(11 / 14)
    assert rows[1]["success"]["real"] == pytest.approx(3 / 14)  # starts 4, 5, 6 of episode 0
    # a model or trajectories without success: no success row
    assert kstep_errors(_ShiftModel(), trajectories, ks=(1,))[1]["success"] is None
    plain = kstep_errors(_SuccessModel(), trajectories.exclude("success"), ks=(1,))
    assert plain[1]["success"] is None


def test_kstep_of_a_task_conditioned_model_reads_each_starts_instruction():
    from tensordict import NonTensorStack

    from vlar_torchrl.world_models import StateEnsembleConfig, StateEnsembleWorldModel

    torch.manual_seed(0)
    cfg = StateEnsembleConfig(state_dim=3, action_dim=3, hidden=8, tasks=("left", "right"))
    model = StateEnsembleWorldModel(cfg)
    trajectories, _, _ = _trajectories()
    names = ["left", "right", "right", "left"]
    keys = [STATE, "language_instruction"]
    with pytest.raises(KeyError, match="language_instruction"):
        kstep_errors(model, trajectories, [1, 2], reset_keys=keys)
    trajectories["language_instruction"] = NonTensorStack.from_list([[n] * 12 for n in names])
    rows = kstep_errors(model, trajectories, [1, 2], reset_keys=keys)
    # the same starts under the other task's instruction: another model output, other errors
    swapped = trajectories.clone()
    other = ["right", "left", "left", "right"]
    swapped["language_instruction"] = NonTensorStack.from_list([[n] * 12 for n in other])
    again = kstep_errors(model, swapped, [1, 2], reset_keys=keys)
    assert rows[1]["copy_last_mse"] == again[1]["copy_last_mse"]
    assert rows[1]["mse"] != again[1]["mse"]
