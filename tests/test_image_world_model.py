"""The image world model (encoder, latent dynamics, decoder) and its trainer."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch
from PIL import Image
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env
from vlar_torchrl.trainers import run_dir
from vlar_torchrl.trainers.collect import CollectConfig, collect
from vlar_torchrl.trainers.image_world_model import (
    TrainImageWorldModelConfig,
    train_image_world_model,
)

from vlar_torchrl.cli import main
from vlar_torchrl.policies.simulated_reasoner import make_simulated_reasoner
from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.search import MCTSConfig, MCTSPlanner
from vlar_torchrl.values import LatentProgressValue, ProgressValue, ProgressValueConfig
from vlar_torchrl.world_models import (
    ImageWorldModel,
    ImageWorldModelConfig,
    StateEnsembleWorldModel,
    load_world_model,
)

SIZE = 32
TINY = dict(image_size=SIZE, latent_dim=32, channels=4, hidden=64)
IMAGE = ("observation", "image")


def _tiny(**kw) -> ImageWorldModelConfig:
    return ImageWorldModelConfig(**{**TINY, **kw})


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("iwm") / "demos"
    env = MetaWorldConfig(image_size=SIZE, max_steps=200, steps_after_success=3)
    collect(
        CollectConfig(suite="reach,push", episodes_per_task=4, out=out, num_envs=4, env=env),
        progress=False,
    )
    return out


def _cfg(demos, out, **kw):
    base = dict(data=(demos,), out=out, model=_tiny(), steps=60, batch_size=8, checkpoint_every=20)
    return TrainImageWorldModelConfig(**{**base, **kw})


def _untrained_and_trained(demos, tmp_path, model: ImageWorldModelConfig, steps: int):
    """Metrics of ``model`` after 1 training step and after ``steps``."""
    untrained = train_image_world_model(
        _cfg(demos, tmp_path / "w0", model=model, steps=1), progress=False
    )
    trained = train_image_world_model(
        _cfg(demos, tmp_path / "w", model=model, steps=steps), progress=False
    )
    return untrained, trained


def _frames(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 3, SIZE, SIZE), dtype=torch.uint8, generator=g)


def _weights(model: ImageWorldModel) -> dict:
    return model.networks.state_dict()


def test_reset_encodes_frames_and_steps_any_batch_within_its_specs():
    torch.manual_seed(0)
    model = ImageWorldModel(_tiny())
    images = _frames(3)
    roots = TensorDict({IMAGE: images, ("observation", "state"): torch.ones(3, 39)}, [3])
    state = model.reset(roots)
    with torch.no_grad():
        assert torch.equal(state["observation", "latent"], model.networks.encode(images))
    assert torch.equal(state["observation", "context"], images)
    assert torch.equal(state["observation", "state"], torch.ones(3, 39))  # the real state
    assert not torch.equal(state["observation", "latent"][0], state["observation", "latent"][1])
    td = state.unsqueeze(1).expand(3, 5).clone()
    td["action"] = torch.rand(3, 5, 4) * 2 - 1
    out = model.step(td)["next"]
    obs_keys = list(model.full_observation_spec.keys(True, True))
    assert model.full_observation_spec.expand(3, 5).is_in(out.select(*obs_keys))
    assert model.full_done_spec.expand(3, 5).is_in(out.select(*model.full_done_spec.keys()))
    assert out[IMAGE].shape == (3, 5, 3, SIZE, SIZE) and out[IMAGE].dtype == torch.uint8
    assert out["observation", "state"].shape == (3, 5, 39)
    assert out["reward"].shape == (3, 5, 1) and ((out["reward"] >= 0) & (out["reward"] <= 1)).all()
    # the success probability the search's success_margin reads, and its threshold
    assert torch.equal(out["success_probability"], out["reward"])
    threshold = model.config.success_threshold
    assert torch.equal(out["success"], out["success_probability"] >= threshold)
    # each branch depends on its own action: different actions give different latents
    latent = out["observation", "latent"]
    model.networks.dynamics[-1].weight.data.normal_()  # the initial dynamics is the identity
    out = model.step(td)["next"]
    assert not torch.allclose(
        out["observation", "latent"][0, 0], out["observation", "latent"][0, 1]
    )
    assert latent.shape == (3, 5, 32)
    # the same root in any batch gives the same step
    one = model.step(td[1:2, 2:3])["next"]
    torch.testing.assert_close(one["observation", "latent"], out["observation", "latent"][1:2, 2:3])
    with pytest.raises(KeyError, match="observation', 'image"):
        model.reset(TensorDict({"x": torch.zeros(2)}, [2]))
    with pytest.raises(KeyError, match="observation', 'state"):
        model.reset(TensorDict({IMAGE: images}, [3]))
    with pytest.raises(ValueError, match="image_size=32"):
        model.reset(TensorDict({IMAGE: torch.zeros(2, 3, 64, 64, dtype=torch.uint8)}, [2]))
    with pytest.raises(ValueError, match="action"):
        model.step(td.set("action", torch.zeros(3, 5, 3)))


def test_chunked_model_steps_h_actions():
    model = ImageWorldModel(_tiny(chunk_size=3, predict_state=False))
    assert model.action_spec.shape == (3, 4)
    state = model.reset(TensorDict({IMAGE: _frames(2)}, [2])).unsqueeze(1).expand(2, 4).clone()
    state["action"] = torch.zeros(2, 4, 3, 4)
    out = model.step(state)["next"]
    assert out[IMAGE].shape == (2, 4, 3, SIZE, SIZE)
    assert ("observation", "state") not in out.keys(True, True)
    with pytest.raises(ValueError, match=r"\[\*batch, 3, 4\]"):
        model.step(state.set("action", torch.zeros(2, 4, 4)))


def test_save_load_round_trip_and_refusals(tmp_path):
    torch.manual_seed(1)
    model = ImageWorldModel(_tiny())
    model.networks.state_mean.fill_(0.5)
    model.save_pretrained(tmp_path / "m", extra={"metrics": {"x": 1}})
    again = ImageWorldModel.from_pretrained(tmp_path / "m")
    assert type(load_world_model(tmp_path / "m")) is ImageWorldModel
    roots = TensorDict({IMAGE: _frames(2), ("observation", "state"): torch.rand(2, 39)}, [2])
    td = model.reset(roots).unsqueeze(1).expand(2, 3).clone()
    td["action"] = torch.rand(2, 3, 4)
    a, b = model.step(td.clone())["next"], again.step(td.clone())["next"]
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key
    # the dispatcher loads the state world model too, by its format
    StateEnsembleWorldModel().save_pretrained(tmp_path / "state")
    assert type(load_world_model(tmp_path / "state")) is StateEnsembleWorldModel
    with pytest.raises(ValueError, match="does not hold an image world model"):
        ImageWorldModel.from_pretrained(tmp_path / "state")
    with pytest.raises(FileNotFoundError, match="image-world-model"):
        ImageWorldModel.from_pretrained(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_world_model(tmp_path / "missing")
    # corrupt: bad JSON, truncated weights, weights of another architecture, other format
    for name, edit in {
        "json": lambda d: (d / "config.json").write_text("{not json"),
        "weights": lambda d: (d / "model.safetensors").write_bytes(b"\x00" * 10),
        "shape": lambda d: (d / "config.json").write_text(
            json.dumps(
                {**json.loads((d / "config.json").read_text()), "config": TINY | {"latent_dim": 16}}
            )
        ),
        "format": lambda d: (d / "config.json").write_text(json.dumps({"format": "other"})),
    }.items():
        bad = tmp_path / name
        model.save_pretrained(bad)
        edit(bad)
        with pytest.raises(ValueError, match="corrupt|does not hold"):
            ImageWorldModel.from_pretrained(bad)
        with pytest.raises(ValueError):
            load_world_model(bad)
    (tmp_path / "m" / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError):
        ImageWorldModel.from_pretrained(tmp_path / "m")


def test_trainer_learns_writes_a_strip_and_loads_back(demos, tmp_path):
    untrained, info = _untrained_and_trained(demos, tmp_path, _tiny(), 150)
    assert info["final_loss"] < 0.9 * info["first_loss"]
    # held-out episodes: better than copying the last frame, and than before training
    assert info["val_mse_1"] < info["val_mse_1_copy_last"]
    assert info["val_mse_1"] < untrained["val_mse_1"]
    assert info["val_mse_5"] < min(info["val_mse_5_copy_last"], untrained["val_mse_5"])
    assert info["val_state_mse_5"] < info["val_state_mse_5_copy_last"]
    assert info["val_action_effect_5"] > 0  # its frames depend on the actions
    assert not (tmp_path / "w.partial").exists()
    meta = json.loads((tmp_path / "w" / "config.json").read_text())
    assert meta["format"] == "vlar_torchrl.ImageWorldModel"
    assert meta["metrics"]["val_mse_1"] == info["val_mse_1"]
    assert (tmp_path / "w" / "train_image_world_model_config.json").is_file()
    strip = Image.open(tmp_path / "w" / "strip.png")
    side = 2 * SIZE  # frames are drawn twice their size, 2 px apart: 9 columns, 3 rows
    assert strip.size == (9 * side + 8 * 2, 3 * side + 2 * 2) == tuple(info["strip_size"])
    pixels = torch.tensor(list(strip.getdata()), dtype=torch.float32)
    assert pixels.std() > 10  # an image, not a blank canvas
    model = ImageWorldModel.from_pretrained(tmp_path / "w")
    assert model.config == _tiny()
    with pytest.raises(FileExistsError, match="already exists"):
        train_image_world_model(_cfg(demos, tmp_path / "w"), progress=False)


def test_seeded_and_resumed_runs_give_the_same_weights(demos, tmp_path, monkeypatch, capsys):
    cfg = _cfg(demos, tmp_path / "a", data=(demos, demos))  # two folders, read as one
    train_image_world_model(cfg, progress=False)
    # the same run through the command line
    args = ["train", "image-world-model", "--data", str(demos), str(demos)]
    args += ["--out", str(tmp_path / "b"), "--steps", "60", "--batch-size", "8"]
    args += ["--checkpoint-every", "20", "--model.image-size", str(SIZE)]
    args += ["--model.latent-dim", "32", "--model.channels", "4", "--model.hidden", "64"]
    assert main(args) == 0
    assert "copy last" in capsys.readouterr().out
    a = _weights(ImageWorldModel.from_pretrained(tmp_path / "a"))
    b = _weights(ImageWorldModel.from_pretrained(tmp_path / "b"))
    assert all(torch.equal(a[k], b[k]) for k in a)

    # killed after its second checkpoint, the run resumes to the same weights
    save = run_dir.RunDir.save_checkpoint

    def save_then_die(self, model, optimizer, generator, step):
        save(self, model, optimizer, generator, step)
        if step == 40:
            raise KeyboardInterrupt

    monkeypatch.setattr(run_dir.RunDir, "save_checkpoint", save_then_die)
    resumed = replace(cfg, out=tmp_path / "c")
    with pytest.raises(KeyboardInterrupt):
        train_image_world_model(resumed, progress=False)
    monkeypatch.undo()
    checkpoint = tmp_path / "c.partial" / "checkpoint.pt"
    assert torch.load(checkpoint, weights_only=False)["step"] == 40
    train_image_world_model(resumed, progress=False)
    c = _weights(ImageWorldModel.from_pretrained(tmp_path / "c"))
    assert all(torch.equal(a[k], c[k]) for k in a)
    other = _weights(
        ImageWorldModel.from_pretrained(
            train_image_world_model(
                replace(cfg, out=tmp_path / "d", seed=1, steps=1), progress=False
            )["out"]
        )
    )
    assert not torch.equal(a["to_latent.weight"], other["to_latent.weight"])


def test_planner_searches_imagined_frames_with_an_image_value():
    torch.manual_seed(0)
    model = ImageWorldModel(_tiny(success_threshold=0.99))
    value = ProgressValue(ProgressValueConfig(input="image", image_size=SIZE)).eval()
    planner = MCTSPlanner(
        model,
        KDEPrior(torch.rand(200, 4) * 2 - 1),
        value,
        MCTSConfig(num_samples=16, num_children=4, max_depth=3),
    )
    calls = []
    transition = model.networks.transition

    def counted(latent, action):
        calls.append(latent.shape[0])
        return transition(latent, action)

    model.networks.transition = counted
    roots = TensorDict(
        {
            IMAGE: _frames(3),
            ("observation", "state"): torch.zeros(3, 39),
            ("reasoner", "proposal"): torch.zeros(3, 4),
        },
        [3],
    )
    out = planner(roots)
    assert calls == [3 * 4] * 3  # one batched model call per depth, over all roots' children
    assert out["reasoner", "search", "expansions"].eq(3).all()
    assert not out["reasoner", "search", "fallback"].any()
    values = out["reasoner", "search", "child_value"]
    assert values.shape == (3, 4) and torch.isfinite(values).all()


def test_reasoner_runs_on_an_image_world_model_in_the_env(tmp_path):
    model = ImageWorldModel(_tiny())
    model.save_pretrained(tmp_path / "wm")
    value = ProgressValue(ProgressValueConfig(input="image", image_size=SIZE))
    value.save_pretrained(tmp_path / "value")
    KDEPrior(torch.rand(200, 4) * 2 - 1).save_pretrained(tmp_path / "prior")
    env = make_batched_env(
        "reach", 2, MetaWorldConfig(image_size=SIZE, max_steps=10, return_sim_state=True)
    )
    search = {"num_samples": 16, "num_children": 4, "max_depth": 2}
    with pytest.raises(ValueError, match="oracle"):
        make_simulated_reasoner(
            "reach", env, prior=str(tmp_path / "prior"), world_model=str(tmp_path / "wm")
        )
    policy = make_simulated_reasoner(
        "reach",
        env,
        prior=str(tmp_path / "prior"),
        world_model=str(tmp_path / "wm"),
        value=str(tmp_path / "value"),
        search=search,
    )
    assert isinstance(policy.planner.world_model, ImageWorldModel)
    # the env writes no latent: the planner builds each root with the model's reset
    td = env.rollout(3, policy, break_when_any_done=False)
    assert td["reasoner", "search", "expansions"].ge(1).all()
    assert not td["reasoner", "search", "fallback"].any()
    assert torch.isfinite(td["action"]).all()


def test_progress_head_learns_progress_and_is_the_reasoners_latent_value(demos, tmp_path):
    untrained, info = _untrained_and_trained(demos, tmp_path, _tiny(progress_head=True), 150)
    # held-out successful episodes: the head orders their keyframes by progress, from the
    # encoded frame and from the latent imagined 5 steps ahead, better than untrained
    assert info["val_progress_keyframes"] > 3
    assert info["val_progress_spearman"] > max(0.5, untrained["val_progress_spearman"])
    assert info["val_progress_spearman_5"] > 0.5
    model = ImageWorldModel.from_pretrained(tmp_path / "w")
    assert model.config.progress_head
    value = LatentProgressValue(model)
    roots = TensorDict({IMAGE: _frames(3), ("observation", "state"): torch.zeros(3, 39)}, [3])
    state = model.reset(roots)
    v = value(state.clone())["state_value"]
    expected = torch.sigmoid(model.networks.progress_head(state["observation", "latent"]))
    assert v.shape == (3, 1) and torch.allclose(v, expected)
    children = state.unsqueeze(1).expand(3, 4).clone()
    children["action"] = torch.zeros(3, 4, 4)
    assert value(model.step(children)["next"])["state_value"].shape == (3, 4, 1)

    KDEPrior(torch.rand(200, 4) * 2 - 1).save_pretrained(tmp_path / "prior")
    kwargs = {"prior": str(tmp_path / "prior"), "world_model": str(tmp_path / "w")}
    env_needs = make_simulated_reasoner.env_requirements
    assert env_needs({**kwargs, "value": "latent"})["render"] is True  # the model reads frames
    assert "render" not in env_needs({"prior": kwargs["prior"]})
    env = make_batched_env(
        "reach", 2, MetaWorldConfig(image_size=SIZE, max_steps=6, return_sim_state=True)
    )
    search = {"num_samples": 16, "num_children": 4, "max_depth": 2}
    policy = make_simulated_reasoner("reach", env, value="latent", search=search, **kwargs)
    assert isinstance(policy.planner.value, LatentProgressValue)
    assert policy.planner.value.nets is policy.planner.world_model.networks  # one network
    td = env.rollout(3, policy, break_when_any_done=False)
    child_value = td["reasoner", "search", "child_value"]
    assert torch.isfinite(child_value).all() and child_value.std() > 0

    # the refusals name the fix
    with pytest.raises(ValueError, match="image world model"):
        make_simulated_reasoner("reach", env, value="latent", prior=kwargs["prior"])
    ImageWorldModel(_tiny()).save_pretrained(tmp_path / "no-head")
    with pytest.raises(ValueError, match="--model.progress-head"):
        make_simulated_reasoner(
            "reach",
            env,
            value="latent",
            prior=kwargs["prior"],
            world_model=str(tmp_path / "no-head"),
        )
    state_model = StateEnsembleWorldModel()
    with pytest.raises(TypeError, match="latent"):
        LatentProgressValue(state_model)


def test_scene_decoder_makes_the_latent_describe_the_frame(demos, tmp_path):
    untrained, info = _untrained_and_trained(demos, tmp_path, _tiny(scene_decoder=True), 400)
    # held-out frames painted from their own latent alone are closer than painted from
    # another frame's latent: the latent describes its frame; and training helped
    assert info["val_scene_mse"] < 0.9 * info["val_scene_mse_shuffled"]
    assert info["val_scene_mse"] < 0.5 * untrained["val_scene_mse"]
    model = ImageWorldModel.from_pretrained(tmp_path / "w")
    nets = model.networks
    painted = nets.decode_scene(nets.encode(_frames(2)))
    assert painted.shape == (2, 3, SIZE, SIZE)
    # a training loss only: the search's step gives the same keys as without it
    roots = TensorDict({IMAGE: _frames(2), ("observation", "state"): torch.zeros(2, 39)}, [2])
    plain = ImageWorldModel(_tiny())

    def next_keys(world_model: ImageWorldModel) -> set:
        children = world_model.reset(roots).unsqueeze(1).expand(2, 3).clone()
        children["action"] = torch.zeros(2, 3, 4)
        return set(world_model.step(children)["next"].keys(True, True))

    assert next_keys(model) == next_keys(plain)
    with pytest.raises(ValueError, match="--model.scene-decoder"):
        plain.networks.decode_scene(torch.zeros(1, 32))


def test_horizon_search_runs_on_an_image_world_model_around_a_step_counting_base(tmp_path):
    """The reasoner's default search imagines frames and states with the image world model;
    the drifting expert keys its drift by the step count, which the model does not
    predict and the search carries along each branch."""
    ImageWorldModel(_tiny()).save_pretrained(tmp_path / "wm")
    ProgressValue(ProgressValueConfig(input="image", image_size=SIZE)).save_pretrained(
        tmp_path / "value"
    )
    env = make_batched_env(
        "reach", 2, MetaWorldConfig(image_size=SIZE, max_steps=10, return_sim_state=True)
    )
    policy = make_simulated_reasoner(
        "reach",
        env,
        world_model=str(tmp_path / "wm"),
        value=str(tmp_path / "value"),
        horizon={"horizon": 2, "continuation": 2, "num_children": 3},
    )
    assert type(policy.planner).__name__ == "HorizonPlanner"
    td = env.rollout(4, policy, break_when_any_done=False)
    expansions = td["reasoner", "search", "expansions"]
    assert expansions[:, 0::2].eq(1).all() and expansions[:, 1::2].eq(0).all()  # every H = 2
    assert not td["reasoner", "search", "fallback"].any()
    assert torch.isfinite(td["reasoner", "search", "child_value"]).all()
