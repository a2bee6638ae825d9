"""The reasoner and its tools as TorchRL and LeRobot citizens, under misuse (issue 18):
a stateful base policy on an unbatched env, a value with NaN weights, damaged datasets,
`vlar collect --append` with another camera, a policy factory of the wrong signature,
`DoubleToFloat` on the env, saving a whole reasoner, and a device the machine lacks."""

from __future__ import annotations

import os
import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.envs import InitTracker, TransformedEnv
from vlar_torchrl.envs import make_env

from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.reasoner import ReasonerConfig, VLAReasoner
from vlar_torchrl.search import MCTSConfig
from vlar_torchrl.values import OracleRewardValue
from vlar_torchrl.world_models import SimulatorWorldModel

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
TINY = dict(num_samples=32, num_children=4, max_depth=1)


def _mw_env():
    return TransformedEnv(make_env("reach", render=False, return_sim_state=True), InitTracker())


class ChunkReplayer(TensorDictModuleBase):
    """A deterministic stateful base, like LeRobot's ACT: it predicts a chunk of ``steps``
    actions, then replays it one action per step; its chunk and counter live in the
    tensordict (``"base_chunk"``, ``"base_counter"``), as TorchRL's
    ``MultiStepActorWrapper`` keeps them, and ``predictions`` counts its chunks."""

    def __init__(self, steps=3):
        super().__init__()
        self.steps = steps
        self.weight = torch.linspace(-0.05, 0.05, 39 * 4 * steps).reshape(39, 4 * steps)
        self.predictions = 0
        self.in_keys = [("observation", "state"), "is_init"]
        self.out_keys = ["action", "base_chunk", "base_counter"]

    def forward(self, td):
        fresh = torch.tanh(td.get(("observation", "state")) @ self.weight)
        fresh = fresh.unflatten(-1, (self.steps, 4))
        counter = td.get("base_counter", None)
        replan = td.get("is_init").clone()
        if counter is None:
            replan[:] = True
            counter = torch.zeros_like(replan, dtype=torch.long)
        replan = replan | (counter >= self.steps)
        chunk = torch.where(replan.unsqueeze(-1), fresh, td.get("base_chunk", fresh))
        counter = torch.where(replan, torch.zeros_like(counter), counter)
        self.predictions += int(replan.sum())
        index = counter.unsqueeze(-1).expand(*counter.shape[:-1], 1, 4)
        td.set("action", chunk.gather(-2, index).squeeze(-2))
        td.set("base_chunk", chunk)
        td.set("base_counter", counter + 1)
        return td


def _mw_reasoner(base, alpha=1.0, value=None, **search):
    points = torch.rand(400, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    return VLAReasoner(
        base,
        KDEPrior(points),
        SimulatorWorldModel(make_env("reach", render=False, return_sim_state=True)),
        value or OracleRewardValue(),
        ReasonerConfig(alpha=alpha, search=MCTSConfig(**{**TINY, **search})),
    )


def _seeded(env, policy, steps, seed=3):
    td = env.reset(TensorDict({"episode_seed": torch.tensor([seed])}, []))
    return env.rollout(steps, policy, tensordict=td, auto_reset=False)


# ------------------------------------------------------------------ 1. a stateful base
def _horizon_reasoner(base):
    from vlar_torchrl.search.horizon import HorizonConfig, HorizonPlanner

    model = SimulatorWorldModel(make_env("reach", render=False, return_sim_state=True))
    config = HorizonConfig(horizon=3, continuation=2, num_children=3, num_expansions=1, max_depth=1)
    weight = ChunkReplayer().weight[:, :4]
    rollout = TensorDictModule(  # the closed-loop policy of the imagined steps: stateless
        lambda state: torch.tanh(state @ weight),
        in_keys=[("observation", "state")],
        out_keys=["action"],
    )
    planner = HorizonPlanner(model, OracleRewardValue(), config, rollout_policy=rollout)
    return VLAReasoner(base, config=ReasonerConfig(alpha=1.0), planner=planner)


@pytest.mark.parametrize("planner", ["mcts", "horizon"])
def test_a_stateful_base_keeps_its_state_inside_the_reasoner_on_an_unbatched_env(planner):
    base = ChunkReplayer()
    alone = _seeded(_mw_env(), base, 7)
    assert base.predictions == 3  # a chunk at steps 0, 3 and 6
    inner = ChunkReplayer()
    make = _mw_reasoner if planner == "mcts" else _horizon_reasoner
    reasoned = _seeded(_mw_env(), make(inner), 7)
    assert reasoned.batch_size == torch.Size([7])
    assert inner.predictions == 3  # not one per step
    assert torch.equal(reasoned["base_counter"], alone["base_counter"])
    searched = [True] * 7 if planner == "mcts" else [True, False, False] * 2 + [True]
    assert reasoned["reasoner", "searched"].tolist() == searched
    # alpha = 1: the reasoner executes exactly the base policy's actions
    assert torch.equal(reasoned["action"], alone["action"])


# ------------------------------------------------------------------ 2. a value with NaN weights
def test_a_value_with_nan_weights_warns_once_and_executes_the_exact_base_action():
    from vlar_torchrl.policies import ScriptedExpert

    linear = torch.nn.Linear(39, 1)
    with torch.no_grad():
        linear.weight.fill_(float("nan"))
    value = TensorDictModule(linear, in_keys=[("observation", "state")], out_keys=["state_value"])
    reasoner = _mw_reasoner(ScriptedExpert("reach", noise_std=0.3, seed=1), 0.6, value)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        td = _seeded(_mw_env(), reasoner, 6)
    alarms = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(alarms) == 1, alarms  # once, not at every step
    assert "value TensorDictModule(Linear) has non-finite weights (module.weight)" in alarms[0]
    assert "vlar train value" in alarms[0]
    assert td["reasoner", "search", "fallback"].all()
    assert (reasoner.searches, reasoner.fallbacks) == (6, 6)
    # the base action itself, not 0.6 a + 0.4 a (one float32 ulp off)
    assert torch.equal(td["action"], td["reasoner", "proposal"].clamp(-1, 1))


def test_vlar_eval_counts_the_fallbacks_of_a_value_with_nan_weights(tmp_path, capsys):
    """Through the real runner: results.json and the table count the searched decisions
    and their fallbacks per task, one warning line says most searches fell back, a
    resumed run reads the counts back from its log, and a sound value shows 0."""
    import json

    from vlar_torchrl.envs import MetaWorldConfig

    from vlar_torchrl.evaluation import EvalConfig, evaluate, format_table
    from vlar_torchrl.values import ProgressValue, ProgressValueConfig

    broken = ProgressValue(ProgressValueConfig(input="state", hidden=8))
    with torch.no_grad():
        broken.head[0].weight.fill_(float("nan"))
    broken.save_pretrained(tmp_path / "nan-value")

    def run(value, name):
        args = {"value": value, "planner": "paper", "proposal": "gaussian", "search": TINY}
        cfg = EvalConfig(
            policy="reasoner",
            policy_args=json.dumps(args),
            suite="reach",
            episodes=1,
            num_envs=1,
            log_images=False,
            env=MetaWorldConfig(render=False, max_steps=6),
            out=tmp_path / name,
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # the reasoner's own warning
            result = evaluate(cfg, progress=False)
        return result, json.loads((cfg.out / "results.json").read_text()), capsys.readouterr()

    result, saved, printed = run(str(tmp_path / "nan-value"), "nan")
    for block in (saved["tasks"]["reach-v3"], saved["overall"], result["overall"]):
        assert (block["searches"], block["fallbacks"]) == (6, 6)
    table = format_table(result).splitlines()
    assert table[0].split()[-2:] == ["searches", "fallbacks"]
    assert table[2].split()[-2:] == ["6", "6"] and table[-1].split()[-2:] == ["6", "6"]
    alarms = [line for line in printed.err.splitlines() if line.startswith("vlar: warning")]
    assert len(alarms) == 1 and "6 of 6 searches (reach-v3: 6/6)" in alarms[0], printed.err
    again, _, printed = run(str(tmp_path / "nan-value"), "nan")  # resumed: nothing to run
    assert again["tasks"] == result["tasks"] and "6 of 6" in printed.err

    result, saved, printed = run("oracle", "oracle")
    assert (saved["overall"]["searches"], saved["overall"]["fallbacks"]) == (6, 0)
    assert format_table(result).splitlines()[-1].split()[-2:] == ["6", "0"]
    assert "vlar: warning" not in printed.err


# ------------------------------------------------------------------ 3. damaged datasets
@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """One episode of reach, collected by `vlar collect`'s code with 32 px frames."""
    from vlar_torchrl.envs import MetaWorldConfig
    from vlar_torchrl.trainers.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("citizen") / "demos"
    env = MetaWorldConfig(image_size=32, max_steps=200, steps_after_success=2)
    collect(
        CollectConfig(suite="reach", episodes_per_task=1, out=out, num_envs=1, env=env),
        progress=False,
    )
    return out


def _damaged_copy(demos, tmp_path, how):
    import shutil

    root = tmp_path / f"demos-{how}"
    shutil.copytree(demos, root)
    data = root / "data" / "chunk-000" / "file-000.parquet"
    if how == "deleted":
        data.unlink()
    else:
        data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    return root, data


@pytest.mark.parametrize("how", ["deleted", "truncated"])
def test_a_damaged_dataset_is_refused_naming_the_file_and_the_fix(demos, tmp_path, capsys, how):
    from vlar_torchrl.cli import main
    from vlar_torchrl.data import DamagedDatasetError, read_columns

    root, data = _damaged_copy(demos, tmp_path, how)
    with pytest.raises(DamagedDatasetError, match="missing" if how == "deleted" else "truncated"):
        read_columns(root, ["action"])
    commands = {
        "train prior": ["train", "prior", "--dataset", str(root), "--out", str(tmp_path / "prior")],
        "train value": ["train", "value", "--data", str(root), "--out", str(tmp_path / "v")],
        "train lerobot": ["train", "lerobot", "--data", str(root), "--out", str(tmp_path / "l")],
    }
    for name, argv in commands.items():
        assert main(argv) == 2, name
        err = capsys.readouterr().err
        assert f"the dataset {root} is damaged: {data}" in err, (name, err)
        assert "Collect it again" in err and "huggingface" not in err, (name, err)
        assert "Traceback" not in err


def test_episode_count_of_a_dataset_without_readable_metadata_is_refused(demos, tmp_path):
    import json
    import shutil

    from vlar_torchrl.data import DamagedDatasetError, dataset_episodes

    root = tmp_path / "demos"
    shutil.copytree(demos, root)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert dataset_episodes(root) == info["total_episodes"] > 0
    (root / "meta" / "info.json").write_text("{")
    with pytest.raises(DamagedDatasetError, match="info.json.*collect it again"):
        dataset_episodes(root)
    with pytest.raises(DamagedDatasetError, match="not a readable LeRobot dataset"):
        dataset_episodes(tmp_path / "nothing")


def test_append_to_a_damaged_dataset_names_the_file(demos, tmp_path):
    from vlar_torchrl.envs import MetaWorldConfig
    from vlar_torchrl.trainers.collect import CollectConfig, collect

    from vlar_torchrl.data import DamagedDatasetError

    root, data = _damaged_copy(demos, tmp_path, "truncated")
    env = MetaWorldConfig(image_size=32, max_steps=200, steps_after_success=2)
    cfg = CollectConfig(suite="reach", episodes_per_task=1, out=root, append=True, env=env)
    with pytest.raises(DamagedDatasetError, match=f"{data} is not a readable parquet file"):
        collect(cfg, progress=False)


# ------------------------------------------------------------------ 4. append, another camera
def test_append_with_another_camera_is_refused(demos, tmp_path):
    import shutil

    from vlar_torchrl.envs import MetaWorldConfig
    from vlar_torchrl.trainers.collect import CollectConfig, collect

    root = tmp_path / "demos"
    shutil.copytree(demos, root)
    env = MetaWorldConfig(image_size=32, camera="topview", max_steps=200, steps_after_success=2)
    cfg = CollectConfig(suite="reach", episodes_per_task=1, out=root, append=True, env=env)
    with pytest.raises(ValueError, match="frames are from camera 'corner4'.*from 'topview'"):
        collect(cfg, progress=False)
    assert not (tmp_path / "demos.partial").exists()  # refused before collecting anything
    env = MetaWorldConfig(image_size=32, render_quality="full", max_steps=200)
    cfg = CollectConfig(suite="reach", episodes_per_task=1, out=root, append=True, env=env)
    with pytest.raises(ValueError, match="quality 'fast'.*from 'full'.*--env.render-quality"):
        collect(cfg, progress=False)


# ------------------------------------------------------- 5. a factory of the wrong signature
def test_a_policy_factory_of_the_wrong_signature_is_named(tmp_path, capsys):
    from vlar_torchrl.cli import main
    from vlar_torchrl.policies import load_policy_factory

    argv = ["eval", "--policy", "os:getcwd", "--suite", "reach", "--episodes", "1"]
    argv += ["--env.max-steps", "5", "--env.no-render", "--no-log-images"]
    assert main([*argv, "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "policy factory 'os:getcwd' cannot be called as a policy factory: getcwd()" in err
    assert "factory(task: str, env: EnvBase, **policy_args)" in err
    assert "Traceback" not in err
    # a factory taking (task, env=None, **options) and a policy class taking the task load
    assert load_policy_factory("vlar_torchrl.policies.expert:ScriptedExpert")
    assert load_policy_factory("vlar_torchrl.components:make_reasoner_from_spec")


# ------------------------------------------------------------------ 6. DoubleToFloat on the env
def test_double_to_float_on_the_env_fails_early_naming_sim_state():
    from torchrl.envs import Compose, DoubleToFloat

    from vlar_torchrl.policies import ScriptedExpert

    env = TransformedEnv(
        make_env("reach", render=False, return_sim_state=True),
        Compose(InitTracker(), DoubleToFloat()),
    )
    assert env.observation_spec["sim_state"].dtype == torch.float32
    reasoner = _mw_reasoner(ScriptedExpert("reach"), 0.6)
    with pytest.raises(ValueError, match="sim_state must stay float64.*DoubleToFloat's in_keys"):
        env.rollout(2, reasoner)
    # the world model alone refuses a float32 state too, before stepping anything
    model = SimulatorWorldModel(make_env("reach", render=False, return_sim_state=True))
    root = env.reset().select("sim_state").unsqueeze(0)
    root["action"] = torch.zeros(1, 4)
    with pytest.raises(ValueError, match="'sim_state' as torch.float32.*must stay float64"):
        model.step(root)


# ------------------------------------------------------------------ 7. saving a whole reasoner
def test_a_whole_reasoner_saves_and_loads_to_the_same_actions(tmp_path):
    import shutil

    from vlar_torchrl.envs import MetaWorldConfig, make_batched_env

    from vlar_torchrl.reasoner_io import SpecReasoner
    from vlar_torchrl.values import ProgressValue, ProgressValueConfig
    from vlar_torchrl.world_models import StateEnsembleConfig, StateEnsembleWorldModel

    torch.manual_seed(0)  # untrained weights: what matters is that they come back
    parts = tmp_path / "parts"
    StateEnsembleWorldModel(StateEnsembleConfig(members=2, hidden=16)).save_pretrained(parts / "wm")
    ProgressValue(ProgressValueConfig(input="state", hidden=16)).save_pretrained(parts / "v")
    KDEPrior(torch.rand(300, 4) * 2 - 1).save_pretrained(parts / "prior")
    spec = {
        "base": {"policy": "drifting-expert", "args": {"seed": 3}},
        "world_model": {"type": "state-ensemble", "path": str(parts / "wm")},
        "value": {"type": "progress", "path": str(parts / "v")},
        "prior": {"path": str(parts / "prior")},
        "planner": {"type": "paper", "search": {**TINY, "seed": 7}},
        "alpha": 0.5,
    }

    def actions(reasoner):
        env = make_batched_env("reach", 1, MetaWorldConfig(render=False, max_steps=20))
        td = env.reset(TensorDict({"episode_seed": torch.tensor([[4]])}, [1]))
        return env.rollout(5, reasoner, tensordict=td, auto_reset=False)["action"]

    reasoner = SpecReasoner.from_spec(spec, "reach")
    expected = actions(reasoner)
    folder = tmp_path / "saved"
    reasoner.save_pretrained(folder)
    shutil.rmtree(parts)  # the saved folder is self-contained
    assert sorted(p.name for p in folder.iterdir()) == [
        "config.json",
        "prior",
        "value",
        "world_model",
    ]
    again = SpecReasoner.from_pretrained(folder)
    assert again.task == "reach" and again.reasoner_spec.planner.type == "paper"
    assert torch.equal(actions(again), expected)
    again.save_pretrained(folder)  # a loaded reasoner saves again, over its own folder
    assert torch.equal(actions(SpecReasoner.from_pretrained(folder)), expected)
    # a component's folder is not a reasoner's, and says how to load it
    with pytest.raises(ValueError, match="format 'vlar_torchrl.StateEnsembleWorldModel'"):
        SpecReasoner.from_pretrained(folder / "world_model")


# ------------------------------------------------------------------ 8. a device the machine lacks
def test_a_device_the_machine_lacks_is_named_with_the_fix(tmp_path, monkeypatch):
    from vlar_torchrl.checks import check_device
    from vlar_torchrl.policies.lerobot_policy import LeRobotPolicy
    from vlar_torchrl.values import ProgressValue, ProgressValueConfig
    from vlar_torchrl.world_models import StateEnsembleWorldModel

    ProgressValue(ProgressValueConfig(input="state", hidden=8)).save_pretrained(tmp_path / "v")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # as on a CPU machine
    no_gpu = "device 'cuda', but this machine has no usable CUDA GPU.*device='cpu'"
    sim = make_env("reach", render=False, return_sim_state=True)
    value_folder, act_folder = tmp_path / "v", tmp_path / "act"
    for build, what in [
        (lambda: check_device("cuda", "the model"), "the model"),
        (lambda: StateEnsembleWorldModel(device="cuda"), "StateEnsembleWorldModel"),
        (lambda: SimulatorWorldModel(sim, device="cuda"), "SimulatorWorldModel"),
        (lambda: ProgressValue.from_pretrained(value_folder, device="cuda"), "ProgressValue"),
        (lambda: LeRobotPolicy.from_pretrained(act_folder, device="cuda"), "the LeRobot policy"),
    ]:
        with pytest.raises(ValueError, match=f"{what}.* was given {no_gpu}"):
            build()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ValueError, match=r"'cuda:3', but this machine has 1 CUDA GPU\(s\)"):
        check_device("cuda:3")
    with pytest.raises(ValueError, match="'gpu' is not a device name"):
        check_device("gpu")
    assert check_device("cpu") == torch.device("cpu") and check_device(None) is None


def test_a_lerobot_policy_keeps_its_action_queue_inside_the_reasoner(tmp_path):
    from test_lerobot_policy import SIZE, _diffusion_folder

    from vlar_torchrl.policies.lerobot_policy import LeRobotPolicy

    folder = _diffusion_folder(tmp_path / "ddpm")

    def rollout(policy):
        env = make_env("reach", image_size=SIZE, return_sim_state=True)
        return _seeded(env, policy, 6)

    alone = rollout(LeRobotPolicy.from_pretrained(folder))
    reasoned = rollout(_mw_reasoner(LeRobotPolicy.from_pretrained(folder), num_samples=8))
    assert reasoned["reasoner", "searched"].all()
    assert torch.equal(reasoned["action"], alone["action"])  # alpha = 1: the base's actions


def test_to_tensor_image_is_named_and_its_shape_tolerant_form_acts_the_same():
    """TorchRL's ToTensorImage permutes the env's channels-first frames: the policy and the
    image value name it; with shape_tolerant=True (float in [0, 1]) they act as on uint8."""
    from torchrl.envs import ToTensorImage

    from vlar_torchrl.policies.visuomotor import VisuomotorConfig, VisuomotorPolicy
    from vlar_torchrl.values import ProgressValue, ProgressValueConfig

    torch.manual_seed(0)
    policy = VisuomotorPolicy(
        VisuomotorConfig(instructions=["Reach a goal position"], image_size=32)
    ).eval()
    value = ProgressValue(ProgressValueConfig(input="image", image_size=32)).eval()
    image = ("observation", "image")

    def env(**kw):
        bare = make_env("reach", image_size=32)
        if kw.get("bare"):
            return bare
        return TransformedEnv(bare, ToTensorImage(in_keys=[image], **kw))

    bare = env(bare=True).reset(TensorDict({"episode_seed": torch.tensor([3])}, []))
    permuted = env().reset(TensorDict({"episode_seed": torch.tensor([3])}, []))
    assert permuted[image].shape == (32, 3, 32)
    for module in (policy, value):
        with pytest.raises(ValueError, match=r"shape_tolerant=True"):
            module(permuted.clone())
    tolerant = env(shape_tolerant=True).reset(TensorDict({"episode_seed": torch.tensor([3])}, []))
    assert tolerant[image].dtype == torch.float32 and tolerant[image].shape == (3, 32, 32)
    assert torch.equal(policy(tolerant.clone())["action"], policy(bare.clone())["action"])
    assert torch.allclose(
        value(tolerant.clone())["state_value"], value(bare.clone())["state_value"], atol=1e-6
    )
