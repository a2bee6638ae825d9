"""LeRobot policies as base policies, and their training through LeRobot's own trainer."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env, make_env
from vlar_torchrl.trainers.collect import CollectConfig, collect
from vlar_torchrl.trainers.lerobot_policy import (
    TrainLeRobotConfig,
    lerobot_train_args,
    train_lerobot,
)

from vlar_torchrl.evaluation import EvalConfig, evaluate
from vlar_torchrl.policies import LeRobotPolicy, load_policy_factory
from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.reasoner import ReasonerConfig, VLAReasoner
from vlar_torchrl.search import MCTSConfig
from vlar_torchrl.values import OracleRewardValue
from vlar_torchrl.world_models import SimulatorWorldModel

SIZE = 32
INPUT_KEYS = [
    ("observation", "image"),
    ("observation", "state"),
    "step_count",
    "episode_seed",
    "language_instruction",
]
# a tiny ACT: LeRobot's smallest backbone (ResNet-18) with a 32-wide transformer
ACT_OPTIONS = dict(width=32, layers=1, chunk_size=8, n_action_steps=4, batch_size=4)
STEPS, EVERY = 30, 10


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "demos"
    env = MetaWorldConfig(image_size=SIZE, max_steps=150, steps_after_success=3)
    collect(
        CollectConfig(suite="reach", episodes_per_task=2, out=out, num_envs=2, env=env),
        progress=False,
    )
    return out


def _act_cfg(demos, out) -> TrainLeRobotConfig:
    return TrainLeRobotConfig(
        policy="act", data=demos, out=out, steps=STEPS, checkpoint_every=EVERY, log_every=5,
        **ACT_OPTIONS,
    )  # fmt: skip


@pytest.fixture(scope="module")
def act(demos, tmp_path_factory):
    """An ACT trained by `vlar train lerobot`, killed after its first checkpoint and
    resumed by the same command; returns what the test of resuming checks."""
    out = tmp_path_factory.mktemp("act") / "act"
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in ACT_OPTIONS.items()]
    command = [
        sys.executable, "-m", "vlar_torchrl.cli", "train", "lerobot", "--policy", "act",
        "--data", str(demos), "--out", str(out), f"--steps={STEPS}",
        f"--checkpoint-every={EVERY}", "--log-every=5", *flags,
    ]  # fmt: skip
    proc = subprocess.Popen(
        command,
        env={**os.environ},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # its own process group: the kill reaches LeRobot's trainer
    )
    last = Path(str(out) + ".partial") / "lerobot" / "checkpoints" / "last"
    deadline = time.time() + 180
    while not (last / "training_state" / "training_step.json").exists():
        assert proc.poll() is None and time.time() < deadline, "training ended before a checkpoint"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = json.loads((last / "training_state" / "training_step.json").read_text())["step"]
    finished_early = out.exists()
    at_first = last.parent / f"{EVERY:06d}" / "pretrained_model" / "model.safetensors"
    first_weights = load_file(at_first)
    info = train_lerobot(_act_cfg(demos, out), progress=False)
    return {
        "out": out,
        "killed_at": killed_at,
        "finished_early": finished_early,
        "info": info,
        "first_weights": first_weights,
    }


def _diffusion_folder(folder: Path, scheduler: str = "DDPM") -> Path:
    """An untrained tiny Diffusion policy in LeRobot's folder format (weights, processors)."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    cfg = DiffusionConfig(
        input_features={
            "observation.image": PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)),
            "observation.state": PolicyFeature(FeatureType.STATE, (39,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        n_obs_steps=2, horizon=8, n_action_steps=4, down_dims=(16, 32), kernel_size=3,
        n_groups=4, diffusion_step_embed_dim=16, spatial_softmax_num_keypoints=4,
        noise_scheduler_type=scheduler, num_inference_steps=3, device="cpu",
    )  # fmt: skip
    stats = {
        "observation.image": {
            "mean": torch.full((3, 1, 1), 0.5),
            "std": torch.full((3, 1, 1), 0.25),
        },
        "observation.state": {"min": -torch.ones(39), "max": torch.ones(39)},
        "action": {"min": -torch.ones(4), "max": torch.ones(4)},
    }
    torch.manual_seed(0)
    DiffusionPolicy(cfg).save_pretrained(folder)
    for processor in make_pre_post_processors(cfg, dataset_stats=stats):
        processor.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def diffusion(tmp_path_factory):
    return _diffusion_folder(tmp_path_factory.mktemp("diffusion") / "ddpm", "DDPM")


@pytest.fixture(scope="module")
def env1():
    env = make_batched_env("reach", 1, image_size=SIZE, max_steps=100)
    yield env
    env.close()


def _rollout(env, policy, seeds, steps):
    n = len(seeds)
    start = env.reset(TensorDict({"episode_seed": torch.tensor(seeds).reshape(n, 1)}, [n]))
    return env.rollout(steps, policy, tensordict=start, auto_reset=False)


# ------------------------------------------------------------------------------ training
def test_killed_training_resumes_through_lerobot_and_refuses_a_finished_out(act, demos):
    info, out = act["info"], act["out"]
    assert not act["finished_early"]
    assert EVERY <= act["killed_at"] < STEPS
    assert info["resumed_from"] == act["killed_at"] and info["steps"] == STEPS
    assert info["last_loss"] is not None and info["losses"]  # LeRobot's log lines were read
    assert not Path(str(out) + ".partial").exists()
    saved = json.loads((out / "train_lerobot_config.json").read_text())
    assert saved == _act_cfg(demos, out).to_json()
    model = out / "pretrained_model"
    lerobot_cfg = json.loads((model / "train_config.json").read_text())
    assert lerobot_cfg["steps"] == STEPS and lerobot_cfg["seed"] == 0
    assert lerobot_cfg["policy"]["pretrained_backbone_weights"] is None
    assert info["model_bytes"] == sum(p.stat().st_size for p in model.iterdir())
    assert not (out / "lerobot").exists()  # checkpoints with optimiser states are dropped
    with pytest.raises(FileExistsError, match="already exists"):
        train_lerobot(_act_cfg(demos, out), progress=False)


def test_training_is_seeded(act, demos, tmp_path):
    # a fresh run of EVERY steps with the same seed gives the killed run's first checkpoint
    cfg = _act_cfg(demos, tmp_path / "again")
    cfg.steps = cfg.checkpoint_every = EVERY
    info = train_lerobot(cfg, progress=False)
    again = load_file(Path(info["pretrained_model"]) / "model.safetensors")
    first = act["first_weights"]
    assert again.keys() == first.keys()
    assert all(torch.equal(again[k], first[k]) for k in first)
    final = load_file(act["out"] / "pretrained_model" / "model.safetensors")
    assert not all(torch.equal(final[k], first[k]) for k in first)  # 20 more steps moved it


def test_training_config_is_checked():
    with pytest.raises(ValueError, match="n_action_steps"):
        TrainLeRobotConfig(policy="act", chunk_size=4, n_action_steps=8).validate()
    with pytest.raises(ValueError, match="multiple of"):
        TrainLeRobotConfig(policy="diffusion", chunk_size=10, layers=2).validate()
    with pytest.raises(ValueError, match="without the dashes"):
        TrainLeRobotConfig(lerobot_args=("--policy.dropout=0.0",)).validate()
    cfg = TrainLeRobotConfig(
        policy="diffusion", width=32, layers=3, lerobot_args=("policy.dropout=0.0",)
    )
    args = lerobot_train_args(cfg, "out")
    assert "--policy.down_dims=[32, 64, 128]" in args and args[-1] == "--policy.dropout=0.0"
    assert "--policy.noise_scheduler_type=DDIM" in args and "--wandb.enable=false" in args
    with pytest.raises(FileNotFoundError, match="meta/info.json"):
        train_lerobot(TrainLeRobotConfig(data=Path("/nonexistent/data")), progress=False)


# ------------------------------------------------------------------------------ the policy
def test_act_rolls_out_on_a_batched_env_through_the_registry(act):
    env = make_batched_env("reach", 2, image_size=SIZE, max_steps=100)
    policy = load_policy_factory("lerobot")("reach", env, path=str(act["out"]))
    assert policy.type == "act" and policy.n_action_steps == ACT_OPTIONS["n_action_steps"]
    td = env.rollout(9, policy)
    env.close()
    action = td["action"]
    assert action.shape == (2, 9, 4) and bool(torch.isfinite(action).all())
    assert bool((action.abs() <= 1).all())  # clipped to the env's action spec
    # one chunk of 4 per env, executed action by action, then a new one
    assert td["lerobot", "action_index"][0].tolist() == [1, 2, 3, 4, 1, 2, 3, 4, 1]
    assert td["lerobot", "actions"].shape == (2, 9, 4, 4)
    chunk = td["lerobot", "actions"][:, 0]
    assert torch.equal(action[:, :4], chunk.clamp(-1, 1))


@pytest.mark.parametrize("kind", ["act", "diffusion-ddim"])
def test_queue_equals_lerobot_select_action_on_one_env(kind, act, env1, tmp_path):
    if kind == "act":
        policy = LeRobotPolicy.from_pretrained(act["out"], env=env1)
    else:  # DDIM: deterministic given the initial noise, which select_action takes
        folder = _diffusion_folder(tmp_path / "ddim", "DDIM")
        policy = LeRobotPolicy.from_pretrained(folder, env=env1)
    traj = _rollout(env1, policy, [3], 14)[0]
    lerobot, pre, post = policy.policy, policy.preprocessor, policy.postprocessor
    lerobot.reset()
    expected = []
    for t in range(traj.shape[0]):
        frame = traj[t]
        batch = {
            "observation.image": frame["observation", "image"][None].float() / 255,
            "observation.state": frame["observation", "state"][None],
            "task": [frame["language_instruction"]],
        }
        kwargs = {}
        if kind != "act":
            kwargs["noise"] = policy.chunk_noise(torch.tensor([3]), torch.tensor([t]))
        expected.append(post(lerobot.select_action(pre(batch), **kwargs))[0].clamp(-1, 1))
    assert torch.equal(torch.stack(expected), traj["action"])


def _inputs(traj, t):
    return traj[0, t].select(*INPUT_KEYS)


@pytest.mark.parametrize("kind", ["act", "diffusion-ddpm"])
def test_envs_starting_episodes_at_different_times_act_as_if_alone(kind, act, diffusion, env1):
    folder = act["out"] if kind == "act" else diffusion
    policy = LeRobotPolicy.from_pretrained(folder, env=env1)
    steps, late = 13, 5
    a = _rollout(env1, policy, [0], steps)
    b = _rollout(env1, policy, [1], steps - late)
    c = _rollout(env1, policy, [2], late)
    # env 0 runs episode a from t = 0; env 1 runs c, then starts episode b at t = late
    # (step_count 0), 3 steps into a chunk of env 0
    carried, rows0, rows1 = None, [], []
    for t in range(steps):
        other = _inputs(c, t) if t < late else _inputs(b, t - late)
        td = torch.stack([_inputs(a, t), other])
        if carried is not None:
            td.update(carried)
        out = policy(td)
        carried = out.select("lerobot")
        rows0.append(out["action"][0])
        rows1.append(out["action"][1])
    torch.testing.assert_close(torch.stack(rows0), a["action"][0], atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.stack(rows1[late:]), b["action"][0], atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.stack(rows1[:late]), c["action"][0], atol=1e-5, rtol=0)


def test_diffusion_is_deterministic_with_its_seed(diffusion, env1):
    policy = LeRobotPolicy.from_pretrained(diffusion, env=env1)
    rng = torch.random.get_rng_state()
    first = _rollout(env1, policy, [4], 9)["action"]
    assert torch.equal(torch.random.get_rng_state(), rng)  # the caller's RNG is left alone
    again = _rollout(env1, policy, [4], 9)["action"]
    other = LeRobotPolicy.from_pretrained(diffusion, env=env1, seed=1)
    reseeded = _rollout(env1, other, [4], 9)["action"]
    assert torch.equal(first, again)
    assert not torch.allclose(first, reseeded)
    history = _rollout(env1, policy, [4], 3)["lerobot", "history", "observation.image"]
    assert history.shape == (1, 3, 2, 3, SIZE, SIZE)  # n_obs_steps = 2 raw frames per step


def test_chunk_output_writes_fresh_chunks_for_a_chunk_consumer(diffusion):
    policy = LeRobotPolicy.from_pretrained(diffusion, chunk_output=True)
    td = TensorDict(
        {
            ("observation", "image"): torch.randint(0, 255, (3, 3, SIZE, SIZE), dtype=torch.uint8),
            ("observation", "state"): torch.randn(3, 39),
            "step_count": torch.tensor([[0], [7], [7]]),
            "episode_seed": torch.tensor([[0], [1], [1]]),
        },
        [3],
    )
    out = policy(td.clone())
    chunk = out["vla_action", "chunk"]
    assert chunk.shape == (3, 4, 4) and torch.equal(out["action"], chunk[:, 0])
    assert "lerobot" not in out.keys()  # stateless: a consumer calls it once per chunk
    again = policy(td[1:].clone())["vla_action", "chunk"]  # the same chunks in another batch
    torch.testing.assert_close(again, chunk[1:], atol=1e-5, rtol=0)


def test_reasoner_refines_the_chunks_of_a_lerobot_policy(diffusion):
    base = LeRobotPolicy.from_pretrained(diffusion, chunk_output=True)
    k = base.n_action_steps
    world = SimulatorWorldModel(
        make_env("reach", render=False, return_sim_state=True), chunk_size=k
    )
    search = MCTSConfig(num_samples=8, num_children=2, max_depth=1)
    reasoner = VLAReasoner(
        base,
        KDEPrior(torch.rand(200, k * 4) * 2 - 1),
        world,
        OracleRewardValue(),
        ReasonerConfig(alpha=0.5, chunk_size=k, search=search),
    )
    env = make_env("reach", image_size=SIZE, return_sim_state=True)
    td = env.rollout(2 * k, reasoner)
    assert td["action"].shape == (2 * k, 4)
    assert td["reasoner", "searched"].tolist() == ([True] + [False] * (k - 1)) * 2
    # each executed chunk is the injected chunk, action by action
    chunk = td["reasoner", "chunk"]
    assert torch.equal(td["action"][:k], chunk[0]) and torch.equal(td["action"][k:], chunk[k])


def test_eval_runs_a_lerobot_policy(act, tmp_path):
    cfg = EvalConfig(
        policy="lerobot", policy_args=json.dumps({"path": str(act["out"])}), suite="reach",
        episodes=2, num_envs=2, log_images=False, out=tmp_path / "eval",
        env=MetaWorldConfig(image_size=SIZE, max_steps=15),
    )  # fmt: skip
    result = evaluate(cfg, progress=False)
    assert result["overall"]["episodes"] == 2
    assert result["overall"]["mean_length"] == 15  # an untrained ACT does not reach in 15 steps


# ------------------------------------------------------------------------------ refusals
def _copy(folder: Path, to: Path) -> Path:
    shutil.copytree(folder, to)
    return to


def test_refuses_folders_whose_weights_do_not_load(act, tmp_path):
    model = act["out"] / "pretrained_model"
    truncated = _copy(model, tmp_path / "truncated")
    data = (truncated / "model.safetensors").read_bytes()
    (truncated / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated") as err:
        LeRobotPolicy.from_pretrained(truncated)
    assert str(truncated) in str(err.value)

    renamed = _copy(model, tmp_path / "renamed")
    tensors = load_file(renamed / "model.safetensors")
    name = "model.action_head.weight"
    tensors["model.action_head_renamed.weight"] = tensors.pop(name)
    save_file(tensors, renamed / "model.safetensors")
    with pytest.raises(ValueError, match="did not load") as err:
        LeRobotPolicy.from_pretrained(renamed)
    message = str(err.value)
    assert name in message and "model.action_head_renamed.weight" in message
    assert str(renamed) in message

    with pytest.raises(FileNotFoundError, match="does not exist"):
        LeRobotPolicy.from_pretrained(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="not a LeRobot policy folder"):
        LeRobotPolicy.from_pretrained(tmp_path / "empty")
    no_processor = _copy(model, tmp_path / "no_processor")
    (no_processor / "policy_preprocessor.json").unlink()
    with pytest.raises(FileNotFoundError, match="policy_preprocessor.json"):
        LeRobotPolicy.from_pretrained(no_processor)
    with pytest.raises(ValueError, match="lerobot policy needs its folder"):
        load_policy_factory("lerobot")("reach", None)


def test_refuses_images_of_another_size(act):
    env = make_batched_env("reach", 1, image_size=16)
    with pytest.raises(ValueError, match="--env.image-size 32"):
        LeRobotPolicy.from_pretrained(act["out"], env=env)
    policy = LeRobotPolicy.from_pretrained(act["out"])
    td = TensorDict(
        {
            ("observation", "image"): torch.zeros(1, 3, 16, 16, dtype=torch.uint8),
            ("observation", "state"): torch.zeros(1, 39),
        },
        [1],
    )
    with pytest.raises(ValueError, match="expects observation.image of shape"):
        policy(td)
    td = TensorDict(
        {
            ("observation", "image"): torch.zeros(1, 3, SIZE, SIZE, dtype=torch.uint8),
            ("observation", "state"): torch.full((1, 39), float("nan")),
        },
        [1],
    )
    with pytest.raises(ValueError, match="non-finite"):
        policy(td)


@pytest.mark.parametrize("carry", [True, False])
def test_act_executes_its_chunks_in_the_look_ahead_as_in_the_env(act, carry):
    # ACT continuing the horizon search's branches in the rendering simulator acts as it
    # does in the env only with its action queue carried along the branch (the planner's
    # policy_state_keys); without it, ACT predicts a new chunk at every imagined step
    from tensordict.nn import TensorDictModule
    from torchrl.envs.utils import step_mdp

    from vlar_torchrl.search.base import policy_state_keys, world_model_keys
    from vlar_torchrl.search.imagine import imagine

    def scene():
        return make_env("reach", image_size=SIZE, return_sim_state=True, max_steps=100)

    env, world = scene(), SimulatorWorldModel(scene)
    policy = LeRobotPolicy.from_pretrained(act["out"], env=env)
    td = env.reset(TensorDict({"episode_seed": torch.tensor([3])}, []))
    for _ in range(2):  # two actions into ACT's first chunk of 4
        td = step_mdp(env.step(policy(td)), keep_other=True)
    root, steps = td.clone(), 6
    real = root.clone()
    for _ in range(steps):
        real = step_mdp(env.step(policy(real)), keep_other=True)
    state_keys, _ = world_model_keys(world)
    queue = policy_state_keys(policy, state_keys)
    assert sorted(queue) == [
        ("lerobot", "action_index"),
        ("lerobot", "actions"),
        ("lerobot", "step"),
    ]
    start = root.select(*state_keys, "step_count", "episode_seed", *queue).unsqueeze(0)
    start.set("language_instruction", [root["language_instruction"]])
    value = TensorDictModule(
        lambda s: torch.zeros(*s.shape[:-1], 1), [("observation", "state")], ["state_value"]
    )
    out = imagine(
        world, policy, value, start, steps, record_at=steps,
        policy_state_keys=tuple(queue) if carry else (),
    )  # fmt: skip
    imagined = out.recorded["sim_state"][0]
    if carry:  # the same physics, bit for bit, and the same queue at the branch's end
        assert torch.equal(imagined, real["sim_state"])
        assert out.recorded["lerobot", "action_index"].tolist() == [
            real["lerobot", "action_index"].item()
        ]
        # the planner keeps the queue in its tree, and its search runs on it
        from vlar_torchrl.search.horizon import HorizonConfig, HorizonPlanner

        planner = HorizonPlanner(
            world,
            value,
            HorizonConfig(horizon=2, continuation=2, num_children=2),
            rollout_policy=policy,
        )
        assert sorted(planner.policy_state_keys) == sorted(queue)
        roots = root.clone()
        roots["reasoner", "proposal"] = policy(root.clone())["action"]
        assert planner(roots)["reasoner", "search", "child_q"].shape == (2,)
    else:
        assert not torch.equal(imagined, real["sim_state"])
