"""The progress value network and its trainer (sec. 3.4, eq. 7)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from scipy.stats import spearmanr
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig
from vlar_torchrl.trainers.collect import CollectConfig, collect
from vlar_torchrl.trainers.value import TrainValueConfig, spearman, train_value

from vlar_torchrl.values import ProgressValue, ProgressValueConfig


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("value") / "demos"
    env = MetaWorldConfig(image_size=32, max_steps=200, steps_after_success=3)
    collect(
        CollectConfig(suite="reach,push", episodes_per_task=5, out=out, num_envs=5, env=env),
        progress=False,
    )
    return out


def _cfg(demos, out, **kw):
    return TrainValueConfig(data=demos, out=out, steps=300, checkpoint_every=100, **kw)


def test_state_value_learns_progress_and_loads_back(demos, tmp_path):
    info = train_value(_cfg(demos, tmp_path / "v"), progress=False)
    assert info["val_spearman"] > 0.6  # held-out episodes, true progress labels
    assert not (tmp_path / "v.partial").exists()
    value = ProgressValue.from_pretrained(tmp_path / "v")
    meta = json.loads((tmp_path / "v" / "config.json").read_text())
    assert meta["metrics"]["val_spearman"] == info["val_spearman"]
    assert (tmp_path / "v" / "train_value_config.json").exists()
    td = TensorDict({("observation", "state"): torch.zeros(2, 3, 39)}, [2, 3])
    assert value(td)["state_value"].shape == (2, 3, 1)  # the planner's [B, k] children
    # the same seed gives the same weights
    train_value(_cfg(demos, tmp_path / "v2"), progress=False)
    again = ProgressValue.from_pretrained(tmp_path / "v2")
    for a, b in zip(value.state_dict().values(), again.state_dict().values()):
        assert torch.equal(a, b)
    with pytest.raises(FileExistsError, match="already exists"):
        train_value(_cfg(demos, tmp_path / "v"), progress=False)


def test_killed_training_resumes_to_the_same_weights(demos, tmp_path):
    steps = 4000
    code = (
        "import torch; torch.set_num_threads(1);"
        "from pathlib import Path;"
        "from vlar_torchrl.trainers.value import TrainValueConfig, train_value;"
        f"train_value(TrainValueConfig(data=Path({str(demos)!r}),"
        f" out=Path({str(tmp_path / 'k')!r}), steps={steps}, checkpoint_every=100),"
        " progress=False)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], env={**os.environ})
    checkpoint = tmp_path / "k.partial" / "checkpoint.pt"
    deadline = time.time() + 120
    while not checkpoint.exists() and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert checkpoint.exists() and not (tmp_path / "k").exists()
    resumed_from = torch.load(checkpoint, weights_only=False)["step"]
    assert 0 < resumed_from < steps
    cfg = TrainValueConfig(data=demos, out=tmp_path / "k", steps=steps, checkpoint_every=100)
    train_value(cfg, progress=False)
    straight = replace(cfg, out=tmp_path / "straight")
    train_value(straight, progress=False)
    a = ProgressValue.from_pretrained(tmp_path / "k").state_dict()
    b = ProgressValue.from_pretrained(tmp_path / "straight").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # an interrupted run that saved a checkpoint is resumed only with the same options
    (tmp_path / "other.partial").mkdir()
    other = replace(cfg, out=tmp_path / "other")
    (tmp_path / "other.partial" / "train_value_config.json").write_text(
        json.dumps({**other.to_json(), "lr": 0.5})
    )
    (tmp_path / "other.partial" / "checkpoint.pt").write_bytes(b"a checkpoint")
    with pytest.raises(FileExistsError, match="lr"):
        train_value(other, progress=False)


def test_image_value_with_a_small_conv_encoder(demos, tmp_path):
    cfg = _cfg(demos, tmp_path / "img", value=ProgressValueConfig(input="image", image_size=32))
    info = train_value(cfg, progress=False)
    assert info["val_frames"] > 0 and info["val_spearman"] == info["val_spearman"]  # not NaN
    value = ProgressValue.from_pretrained(tmp_path / "img")
    td = TensorDict({("observation", "image"): torch.zeros(4, 3, 32, 32, dtype=torch.uint8)}, [4])
    v = value(td)["state_value"]
    assert v.shape == (4, 1) and ((v >= 0) & (v <= 1)).all()


def test_resnet34_needs_local_weights(tmp_path):
    with pytest.raises(ValueError, match="cannot be downloaded"):
        ProgressValue(ProgressValueConfig(input="image", encoder="resnet34"))
    bogus = tmp_path / "resnet34.pth"
    torch.save({"conv1.weight": torch.zeros(1)}, bogus)
    with pytest.raises(ValueError, match="not a ResNet-34"):
        ProgressValue(
            ProgressValueConfig(input="image", encoder="resnet34", backbone_weights=str(bogus))
        )
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "config.json").write_text("{not json")
    (tmp_path / "broken" / "model.safetensors").write_bytes(b"")
    with pytest.raises(ValueError, match="corrupt"):
        ProgressValue.from_pretrained(tmp_path / "broken")
    with pytest.raises(FileNotFoundError, match="train-value|train value"):
        ProgressValue.from_pretrained(tmp_path / "missing")


def test_spearman_matches_scipy_with_ties():
    g = torch.Generator().manual_seed(0)
    a = torch.randint(0, 5, (50,), generator=g).float()
    b = a + torch.randn(50, generator=g)
    assert spearman(a, b) == pytest.approx(spearmanr(a.numpy(), b.numpy()).statistic)


def test_bad_config(demos, tmp_path):
    with pytest.raises(ValueError, match="val_fraction"):
        train_value(_cfg(demos, tmp_path / "x", val_fraction=1.5), progress=False)
    with pytest.raises(FileNotFoundError, match="LeRobot dataset"):
        train_value(_cfg(Path(tmp_path / "none"), tmp_path / "y"), progress=False)


def test_resnet34_backbone_loads_a_local_file_and_stays_frozen(tmp_path):
    from torchvision.models import resnet34

    weights = tmp_path / "resnet34-local.pth"  # torchvision's format (random init here)
    torch.save(resnet34(weights=None).state_dict(), weights)
    cfg = ProgressValueConfig(input="image", encoder="resnet34", backbone_weights=str(weights))
    value = ProgressValue(cfg).train()
    assert not value.encoder.training  # batch norm keeps the file's statistics
    assert not any(p.requires_grad for p in value.encoder.parameters())
    assert all(p.requires_grad for p in value.head.parameters())
    td = TensorDict({("observation", "image"): torch.zeros(2, 3, 64, 64, dtype=torch.uint8)}, [2])
    assert value(td)["state_value"].shape == (2, 1)


def test_the_success_value_scores_only_what_the_world_model_predicts_to_succeed():
    from vlar_torchrl.envs import make_env

    from vlar_torchrl.components import ReasonerSpec
    from vlar_torchrl.policies import ScriptedExpert
    from vlar_torchrl.search.horizon import HorizonConfig, HorizonPlanner
    from vlar_torchrl.values import OracleRewardValue, PredictedSuccessValue
    from vlar_torchrl.world_models import SimulatorWorldModel

    def env():
        return make_env("reach", render=False, return_sim_state=True, seed=5)

    model = SimulatorWorldModel(env())
    real = env()
    td = real.rollout(20, ScriptedExpert("reach"), break_when_any_done=False)[-1]
    root = td.get("next").clone().unsqueeze(0)
    root["reasoner", "proposal"] = torch.zeros(1, 4)
    root["reasoner", "rng_key"] = torch.tensor([3])
    cfg = HorizonConfig(horizon=4, continuation=8, num_children=6, scales=(0.3,))
    stats = {}
    runs = {
        "oracle": (OracleRewardValue(), cfg),
        "success": (PredictedSuccessValue(), cfg),
        "weighted": (OracleRewardValue(), replace(cfg, value_weight=0.25)),
        "weight 0": (OracleRewardValue(), replace(cfg, value_weight=0.0)),
    }
    for name, (value, config) in runs.items():
        planner = HorizonPlanner(model, value, config, rollout_policy=ScriptedExpert("reach"))
        stats[name] = planner.search(root.clone())[1]
    # the same children (the corrections do not read the value) ...
    assert torch.equal(stats["oracle"]["child_correction"], stats["success"]["child_correction"])
    q_oracle, q_success = stats["oracle"]["child_q"][0], stats["success"]["child_q"][0]
    # ... scored 1 exactly where the simulator reached success, 0 elsewhere
    assert set(q_success.tolist()) <= {0.0, 1.0}
    assert torch.equal(q_success == 1.0, q_oracle == 1.0)
    assert 0 < int((q_success == 1.0).sum()) < 6  # some children succeed, not all
    # value_weight w: a predicted success keeps its 1, every other leaf scores w x value;
    # at 0 the oracle value scores as the success value does
    hit = q_oracle == 1.0
    expected = torch.where(hit, q_oracle, 0.25 * q_oracle)
    torch.testing.assert_close(stats["weighted"]["child_q"][0], expected)
    assert torch.equal(stats["weight 0"]["child_q"][0], q_success)
    # the reasoner's option builds it, and it refuses a tensordict without success
    spec = ReasonerSpec.from_dict({"value": "success"})
    assert isinstance(spec.value.build(model), PredictedSuccessValue)
    with pytest.raises(KeyError, match="reads 'success', which this tensordict lacks"):
        PredictedSuccessValue()(TensorDict({"reward": torch.zeros(2, 1)}, batch_size=[2]))
