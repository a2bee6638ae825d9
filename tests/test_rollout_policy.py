"""A rollout policy for imagination: a state policy distilled from a visuomotor base's
own rollouts acts inside a world model that does not render, in the base's place."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, instruction_for
from vlar_torchrl.trainers.collect import CollectConfig, collect
from vlar_torchrl.trainers.policy import TrainPolicyConfig, train_policy

from vlar_torchrl.evaluation import EvalConfig, evaluate
from vlar_torchrl.policies.visuomotor import VisuomotorConfig, VisuomotorPolicy
from vlar_torchrl.prior import KDEPrior

SIZE = 32
REACH = instruction_for("reach")


def _visuomotor_episodes(policy, episodes: int, out, **env) -> dict:
    """``episodes`` reach episodes of the visuomotor policy saved in ``policy``, every one
    kept, collected into ``out`` (``env``: the Meta-World options)."""
    return collect(
        CollectConfig(
            suite="reach", policy="visuomotor", policy_args=json.dumps({"path": str(policy)}),
            keep="all", episodes_per_task=episodes, max_attempts=1, num_envs=episodes, out=out,
            env=MetaWorldConfig(**env),
        ),
        progress=False,
    )  # fmt: skip


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    """A visuomotor base (frozen, untrained), its own rollouts, a state policy distilled
    from them, and a prior."""
    root = tmp_path_factory.mktemp("rollout-policy")
    torch.manual_seed(0)
    base = VisuomotorPolicy(
        VisuomotorConfig(instructions=[instruction_for("reach")], image_size=SIZE)
    )
    base.save_pretrained(root / "base")
    _visuomotor_episodes(root / "base", 3, root / "rollouts", image_size=SIZE, max_steps=40)
    info = train_policy(
        TrainPolicyConfig(
            data=(root / "rollouts",), out=root / "distilled", steps=30, checkpoint_every=30,
            policy=VisuomotorConfig(use_image=False, image_size=SIZE, hidden=32),
        ),
        progress=False,
    )  # fmt: skip
    KDEPrior(
        torch.rand(300, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    ).save_pretrained(root / "prior")
    return root, info


def _options(root, **extra):
    return {
        "base": "visuomotor",
        "base_args": {"path": str(root / "base")},
        "prior": str(root / "prior"),
        "horizon": {"horizon": 2, "continuation": 2, "num_children": 3},
        **extra,
    }


def _eval(root, out, options):
    cfg = EvalConfig(
        policy="reasoner", policy_args=json.dumps(options), suite="reach", episodes=1,
        num_envs=1, log_images=False, out=out, env=MetaWorldConfig(image_size=SIZE, max_steps=6),
    )  # fmt: skip
    return evaluate(cfg, progress=False)


def test_the_distilled_policy_learns_the_bases_actions_from_the_state(parts):
    root, info = parts
    distilled = VisuomotorPolicy.from_pretrained(root / "distilled")
    assert ("observation", "image") not in distilled.in_keys
    assert ("observation", "state") in distilled.in_keys
    # held out by episode: the error against the base's own actions (how good it is is
    # a measurement, bench/, not a test: this base is untrained)
    assert info["val_action_mse"] >= 0 and info["val_action_mse_mean_baseline"] >= 0
    states = torch.randn(5, 39)
    td = distilled(
        TensorDict({("observation", "state"): states, "language_instruction": [REACH] * 5}, [5])
    )
    assert td["action"].shape == (5, 4) and bool((td["action"].abs() <= 1).all())


def test_a_visuomotor_base_in_a_world_model_without_frames_is_refused_naming_the_fix(
    parts, tmp_path
):
    root, _ = parts
    with pytest.raises(ValueError, match=r"observation', 'image'.*rollout_policy"):
        _eval(root, tmp_path / "run", _options(root))


def test_the_distilled_policy_continues_the_branches_in_the_bases_place(parts, tmp_path):
    root, _ = parts
    options = _options(
        root, rollout_policy="visuomotor", rollout_policy_args={"path": str(root / "distilled")}
    )
    result = _eval(root, tmp_path / "run", options)
    overall = result["overall"]
    assert overall["episodes"] == 1 and overall["errors"] == 0
    assert overall["searches"] == 3 and overall["fallbacks"] == 0  # every H = 2 steps


def test_rollout_policy_is_refused_for_a_planner_that_runs_no_policy_in_the_model(parts, tmp_path):
    root, _ = parts
    options = _options(root, planner="paper", rollout_policy="visuomotor")
    options.pop("horizon")
    with pytest.raises(ValueError, match="rollout_policy is the horizon search's"):
        _eval(root, tmp_path / "run", options)


def test_a_state_only_policy_runs_and_is_collected_without_rendering(parts, tmp_path):
    from vlar_torchrl.policies.registry import POLICIES

    root, _ = parts
    needs = POLICIES["visuomotor"].env_requirements
    assert needs({"path": str(root / "base")}) == {"render": True}  # it reads the image
    assert needs({"path": str(root / "distilled")}) == {"render": False}  # the state alone
    assert needs({"path": str(tmp_path / "missing")}) == {"render": True}
    # the distilled policy's own rollouts, on an env that does not render (this failed
    # with a frame/feature mismatch while every visuomotor folder asked for the camera)
    info = _visuomotor_episodes(
        root / "distilled", 1, tmp_path / "rollouts", render=False, max_steps=5
    )
    assert info["episodes"] == 1
    features = json.loads((tmp_path / "rollouts" / "meta" / "info.json").read_text())["features"]
    assert "observation.state" in features and "observation.image" not in features
