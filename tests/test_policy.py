"""The visuomotor base policy, its behaviour-cloning trainer, and collecting a policy's
own failed rollouts with a TorchRL collector."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from interrupted_training import interrupted_after
from rollouts import drifting_rollouts
from safetensors.torch import load_file, save_file
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env
from vlar_torchrl.trainers.collect import CollectConfig, collect, split_by_outcome
from vlar_torchrl.trainers.policy import (
    TrainPolicyConfig,
    chunk_bc_loss,
    chunk_targets,
    random_shift,
    train_policy,
)
from vlar_torchrl.trainers.run_dir import RunDir
from vlar_torchrl.trainers.value import auroc, final_state_auroc

from vlar_torchrl.data import read_columns
from vlar_torchrl.evaluation import EvalConfig, evaluate
from vlar_torchrl.policies import load_policy_factory
from vlar_torchrl.policies.visuomotor import VisuomotorConfig, VisuomotorPolicy
from vlar_torchrl.values import ProgressValue, ProgressValueConfig

REACH = "Reach a goal position"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("policy") / "demos"
    env = MetaWorldConfig(image_size=32, max_steps=200, steps_after_success=3)
    collect(
        CollectConfig(suite="reach,push", episodes_per_task=4, out=out, num_envs=4, env=env),
        progress=False,
    )
    return out


def _cfg(demos, out, **kw):
    kw.setdefault("steps", 40)
    return TrainPolicyConfig(
        data=(demos,),
        out=out,
        checkpoint_every=20,
        policy=VisuomotorConfig(image_size=32, hidden=64),
        **kw,
    )


def _obs(n=2, size=32, instruction=REACH):
    return TensorDict(
        {
            ("observation", "image"): torch.randint(0, 255, (n, 3, size, size), dtype=torch.uint8),
            ("observation", "state"): torch.randn(n, 39),
            "language_instruction": instruction,
        },
        batch_size=[n],
    )


def test_policy_keys_chunks_and_bad_input():
    policy = VisuomotorPolicy(VisuomotorConfig(instructions=[REACH, "Push"], image_size=32))
    td = policy(_obs())
    chunk = td["vla_action", "chunk"]
    assert chunk.shape == (2, 4, 4) and torch.equal(td["action"], chunk[:, 0])
    assert bool((chunk.abs() <= 1).all())
    assert "action" in policy.out_keys and ("vla_action", "chunk") in policy.out_keys
    # the instruction conditions the action
    push = policy(td.clone().set("language_instruction", "Push"))
    assert not torch.equal(push["action"], td["action"])
    with pytest.raises(KeyError, match="not one the policy was trained on"):
        policy(_obs(instruction="Open the door"))
    with pytest.raises(ValueError, match="image size"):
        policy(_obs(size=64))
    # TorchRL's set_keys moves the inputs
    policy.set_keys(image=("observation", "camera"))
    moved = _obs()
    moved["observation", "camera"] = moved.pop(("observation", "image"))
    assert policy(moved)["action"].shape == (2, 4)
    with pytest.raises(ValueError, match="image, the state or both"):
        VisuomotorConfig(use_image=False, use_state=False).validate()


def test_chunk_targets_pad_with_the_last_action_of_each_episode():
    action = torch.arange(10.0).reshape(5, 2)  # episodes [0, 0, 0, 1, 1]
    episode = torch.tensor([0, 0, 0, 1, 1])
    target, valid = chunk_targets(action, episode, 3)
    assert target[1].tolist() == [[2, 3], [4, 5], [4, 5]]  # frame 1: a1, a2, then padding
    assert valid[1].tolist() == [True, True, False]
    assert target[3].tolist() == [[6, 7], [8, 9], [8, 9]]
    assert valid[4].tolist() == [True, False, False]


def test_bc_loss_is_the_masked_chunk_mse_bit_for_bit():
    # two episodes of 4 and 3 frames, chunks of 3: the last frames' chunks are padded
    g = torch.Generator().manual_seed(0)
    action = torch.rand(7, 4, generator=g) * 2 - 1
    episode = torch.tensor([0, 0, 0, 0, 1, 1, 1])
    target, valid = chunk_targets(action, episode, 3)
    assert valid.sum(1).tolist() == [3, 3, 2, 1, 3, 2, 1]
    torch.manual_seed(0)
    config = VisuomotorConfig(instructions=[REACH, "Push"], chunk_size=3, image_size=16, hidden=16)
    net = VisuomotorPolicy(config).net
    image = torch.randint(0, 255, (7, 3, 16, 16), dtype=torch.uint8, generator=g)
    state, task = torch.randn(7, 39, generator=g), torch.tensor([0, 0, 0, 0, 1, 1, 1])
    batch = TensorDict(
        {"image": image, "state": state, "task": task, "action": target, "action_is_pad": ~valid},
        batch_size=[7],
    )
    loss = chunk_bc_loss(net, image=True)(batch)["loss_bc"]
    grads = torch.autograd.grad(loss, list(net.parameters()))
    # the formula the trainer used before BCLoss: each step's MSE over the action's values,
    # averaged over the steps that are not padding
    pred = net(image, state, task)
    formula = (((pred - target) ** 2).mean(-1) * valid.float()).sum() / valid.float().sum()
    expected = torch.autograd.grad(formula, list(net.parameters()))
    assert torch.equal(loss, formula)
    assert all(torch.equal(a, b) for a, b in zip(grads, expected))
    # the padding is left out: moving the padded targets changes nothing
    moved = batch.clone().set("action", torch.where(valid.unsqueeze(-1), target, 5.0))
    assert torch.equal(chunk_bc_loss(net, image=True)(moved)["loss_bc"], loss)
    # a state-only policy's loss reads no image
    config = VisuomotorConfig(instructions=[REACH, "Push"], chunk_size=3, use_image=False)
    state_net = VisuomotorPolicy(config).net
    state_loss = chunk_bc_loss(state_net, image=False)(batch.exclude("image"))["loss_bc"]
    pred = state_net(None, state, task)
    assert torch.equal(state_loss, (((pred - target) ** 2).mean(-1) * valid).sum() / valid.sum())


def test_random_shift_is_seeded_and_only_moves_pixels():
    images = torch.randint(0, 255, (6, 3, 16, 16), dtype=torch.uint8)
    a = random_shift(images, 2, torch.Generator().manual_seed(0))
    b = random_shift(images, 2, torch.Generator().manual_seed(0))
    assert torch.equal(a, b) and a.dtype == torch.uint8 and a.shape == images.shape
    assert not torch.equal(a, images)
    assert torch.equal(random_shift(images, 0, torch.Generator()), images)
    # a shift is a crop of the replicate-padded image: every row of the result is a row
    # segment of the original (here: the centre crop of a shift of exactly 0 is identity)
    padded = torch.nn.functional.pad(images.float(), (2,) * 4, mode="replicate")
    for i in range(6):
        found = any(
            torch.equal(a[i].float(), padded[i, :, y : y + 16, x : x + 16])
            for y in range(5)
            for x in range(5)
        )
        assert found


def test_training_learns_saves_and_is_seeded(demos, tmp_path):
    info = train_policy(_cfg(demos, tmp_path / "p", steps=150), progress=False)
    assert info["val_action_mse"] < info["val_action_mse_mean_baseline"]
    policy = VisuomotorPolicy.from_pretrained(tmp_path / "p")
    assert policy.config.instructions == read_columns(demos, [])["tasks"]
    meta = json.loads((tmp_path / "p" / "config.json").read_text())
    assert meta["metrics"]["val_action_mse"] == info["val_action_mse"]
    saved = json.loads((tmp_path / "p" / "train_policy_config.json").read_text())
    assert saved["data"] == [str(demos)]
    with pytest.raises(FileExistsError, match="already exists"):
        train_policy(_cfg(demos, tmp_path / "p", steps=150), progress=False)
    train_policy(_cfg(demos, tmp_path / "p2", steps=150), progress=False)
    again = VisuomotorPolicy.from_pretrained(tmp_path / "p2")
    for a, b in zip(policy.state_dict().values(), again.state_dict().values()):
        assert torch.equal(a, b)


def test_interrupted_training_resumes_to_the_same_weights(demos, tmp_path):
    train_policy(_cfg(demos, tmp_path / "whole"), progress=False)
    with interrupted_after(27):  # after the checkpoint at step 20
        train_policy(_cfg(demos, tmp_path / "cut"), progress=False)
    assert (tmp_path / "cut.partial" / "checkpoint.pt").exists()
    with pytest.raises(FileExistsError, match="other options"):
        train_policy(_cfg(demos, tmp_path / "cut", steps=41), progress=False)
    train_policy(_cfg(demos, tmp_path / "cut"), progress=False)
    whole = load_file(str(tmp_path / "whole" / "model.safetensors"))
    cut = load_file(str(tmp_path / "cut" / "model.safetensors"))
    assert whole.keys() == cut.keys()
    assert all(torch.equal(whole[k], cut[k]) for k in whole)


def test_an_interrupted_run_refuses_to_resume_on_data_that_changed(tmp_path):
    data = tmp_path / "data"
    (data / "meta").mkdir(parents=True)
    (data / "meta" / "info.json").write_text('{"total_episodes": 4}')
    options, model = {"steps": 10}, torch.nn.Linear(2, 2)
    optimizer = torch.optim.Adam(model.parameters())
    run = RunDir(tmp_path / "run", options, "config.json", data=(data,))
    run.save_checkpoint(model, optimizer, torch.Generator(), 5)
    again = RunDir(tmp_path / "run", options, "config.json", data=(data,))  # same data
    assert again.resume(model, optimizer, torch.Generator()) == 5
    (data / "meta" / "info.json").write_text('{"total_episodes": 6}')  # episodes added
    with pytest.raises(FileExistsError, match=r"data changed since it started \(.*data"):
        RunDir(tmp_path / "run", options, "config.json", data=(data,))
    assert (tmp_path / "run.partial" / "checkpoint.pt").exists()  # nothing lost
    # before its first checkpoint a run kept nothing: one on the new data replaces it
    RunDir(tmp_path / "fresh", options, "config.json", data=(data,))
    (data / "meta" / "info.json").write_text('{"total_episodes": 8}')
    fresh = RunDir(tmp_path / "fresh", options, "config.json", data=(data,))
    assert fresh.resume(model, optimizer, torch.Generator()) == 0
    assert sorted(p.name for p in fresh.finish().iterdir()) == ["config.json"]


def test_a_run_interrupted_before_an_option_existed_resumes_at_its_default(tmp_path):
    model = torch.nn.Linear(2, 2)
    optimizer = torch.optim.Adam(model.parameters())
    old = {"steps": 10, "model": {"hidden": 8}}  # saved before "unroll" and "model.layers"
    now = {"steps": 10, "unroll": 1, "model": {"hidden": 8, "layers": 2}}
    defaults = {"steps": 3000, "unroll": 1, "model": {"hidden": 256, "layers": 2}}
    RunDir(tmp_path / "run", old, "config.json").save_checkpoint(
        model, optimizer, torch.Generator(), 5
    )
    run = RunDir(tmp_path / "run", now, "config.json", defaults=defaults)
    assert run.resume(model, optimizer, torch.Generator()) == 5
    for changed, name in [
        ({"unroll": 4}, "unroll"),
        ({"model": {"hidden": 8, "layers": 3}}, "model.layers"),
    ]:
        with pytest.raises(FileExistsError, match=rf"other options \({name}\)"):
            RunDir(tmp_path / "run", {**now, **changed}, "config.json", defaults=defaults)
    with pytest.raises(
        FileExistsError, match=r"other options \(model.layers, unroll\)"
    ):  # no defaults
        RunDir(tmp_path / "run", now, "config.json")


def test_saved_policy_refuses_corrupt_folders(demos, tmp_path):
    policy = VisuomotorPolicy(VisuomotorConfig(instructions=[REACH], image_size=32, hidden=32))
    policy.save_pretrained(tmp_path / "ok")
    weights = load_file(str(tmp_path / "ok" / "model.safetensors"))
    renamed = {("x" + k if i == 0 else k): v for i, (k, v) in enumerate(weights.items())}
    (tmp_path / "renamed").mkdir()
    save_file(renamed, str(tmp_path / "renamed" / "model.safetensors"))
    (tmp_path / "renamed" / "config.json").write_text((tmp_path / "ok" / "config.json").read_text())
    with pytest.raises(ValueError, match="do not match"):
        VisuomotorPolicy.from_pretrained(tmp_path / "renamed")
    (tmp_path / "ok" / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="corrupt"):
        VisuomotorPolicy.from_pretrained(tmp_path / "ok")
    with pytest.raises(FileNotFoundError, match="vlar train policy"):
        VisuomotorPolicy.from_pretrained(tmp_path / "nothing")


def test_trained_policy_runs_in_batched_envs_and_vlar_eval(demos, tmp_path):
    train_policy(_cfg(demos, tmp_path / "p"), progress=False)
    factory = load_policy_factory("visuomotor")
    with pytest.raises(ValueError, match="not trained on door-open"):
        factory("door-open", None, path=str(tmp_path / "p"))
    env = make_batched_env("reach", 2, MetaWorldConfig(image_size=32, max_steps=20))
    policy = factory("reach", env, path=str(tmp_path / "p"))
    rollout = env.rollout(20, policy, break_when_any_done=False)
    assert rollout["action"].shape == (2, 20, 4)
    assert bool((rollout["action"].abs() <= 1).all())
    # the evaluation switches rendering on for it, whatever the env options say
    result = evaluate(
        EvalConfig(
            policy="visuomotor",
            policy_args=json.dumps({"path": str(tmp_path / "p")}),
            suite="reach",
            episodes=2,
            num_envs=2,
            log_images=False,
            out=tmp_path / "eval",
            env=MetaWorldConfig(render=False, image_size=32, max_steps=20),
        ),
        progress=False,
    )
    assert result["env_used"]["render"] is True
    assert result["overall"]["episodes"] == 2


def test_collector_keeps_only_a_policys_failures_and_is_seeded(tmp_path):
    def run(out):
        return collect(
            CollectConfig(
                suite="reach",
                policy="drifting-expert",
                policy_args=json.dumps({"position_drift": 0.3}),
                keep="failures",
                episodes_per_task=2,
                num_envs=2,
                seed=5,
                out=out,
                env=MetaWorldConfig(render=False, max_steps=60),
            ),
            progress=False,
        )

    info = run(tmp_path / "fail")
    assert info["episodes"] == 2 and info["tasks"][0]["tried"] >= 2
    cols = read_columns(tmp_path / "fail", ["next.success", "episode_seed"])
    assert not bool(cols["next.success"].any())  # only failed episodes were kept
    assert cols["episode_index"].unique().numel() == 2
    # the same seed gives the same layouts
    run(tmp_path / "again")
    again = read_columns(tmp_path / "again", ["episode_seed"])
    assert np.array_equal(cols["episode_seed"].numpy(), again["episode_seed"].numpy())
    with pytest.raises(ValueError, match="keep must be one of"):
        CollectConfig(keep="some").validate()
    with pytest.raises(ValueError, match="unknown policy"):
        CollectConfig(policy="nope").validate()


def test_split_by_outcome_and_the_values_final_state_auroc(tmp_path):
    drifting_rollouts(tmp_path / "rollouts")
    cols = read_columns(tmp_path / "rollouts", ["observation.state", "next.success"])
    episode, success = cols["episode_index"], cols["next.success"].reshape(-1) > 0.5
    won = torch.tensor([bool(success[episode == e].any()) for e in range(6)])
    assert 0 < int(won.sum()) < 6  # both outcomes (fixed by the seed)
    splits = split_by_outcome(tmp_path / "rollouts", tmp_path / "split")
    assert splits == {
        "failures": (~won).nonzero().reshape(-1).tolist(),
        "successes": won.nonzero().reshape(-1).tolist(),
    }
    failures = read_columns(tmp_path / "split" / "failures", ["next.success"])
    assert not bool(failures["next.success"].any())
    assert failures["episode_index"].unique().numel() == int((~won).sum())
    with pytest.raises(FileExistsError):
        split_by_outcome(tmp_path / "rollouts", tmp_path / "split")
    # the AUROC of a value's score of each episode's last state
    torch.manual_seed(0)
    value = ProgressValue(ProgressValueConfig(input="state"))
    report = final_state_auroc(value, [tmp_path / "rollouts"])
    last = torch.tensor([int((episode == e).nonzero().max()) for e in range(6)])
    with torch.no_grad():
        scores = torch.sigmoid(value.logits(cols["observation.state"][last])).reshape(-1)
    assert report["auroc"] == pytest.approx(auroc(scores, won))
    assert report["episodes"] == 6 and report["successes"] == int(won.sum())


def test_auroc_counts_ordered_pairs():
    g = torch.Generator().manual_seed(0)
    scores = torch.randint(0, 5, (40,), generator=g).float()  # many ties
    labels = torch.rand(40, generator=g) < 0.4
    pos, neg = scores[labels], scores[~labels]
    pairs = (pos[:, None] > neg[None]).float() + 0.5 * (pos[:, None] == neg[None]).float()
    assert auroc(scores, labels) == pytest.approx(float(pairs.mean()))
    assert math.isnan(auroc(scores, torch.ones(40, dtype=torch.bool)))  # one class only


def test_chunks_run_open_loop_through_torchrls_multistep_wrapper():
    from torchrl.envs import InitTracker, TransformedEnv
    from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

    torch.manual_seed(0)
    policy = VisuomotorPolicy(VisuomotorConfig(instructions=[REACH], image_size=32))
    env = TransformedEnv(
        make_batched_env("reach", 2, MetaWorldConfig(image_size=32, max_steps=12)), InitTracker()
    )
    td = env.rollout(12, MultiStepActorWrapper(policy, n_steps=4), break_when_any_done=False)
    action, chunk = td["action"], td["vla_action", "chunk"]
    # steps 0-3 play the chunk predicted at step 0, step 4 asks the policy again
    assert torch.equal(action[:, :4], chunk[:, 0].clone())
    fresh = policy(td[:, 4].clone())["vla_action", "chunk"]
    assert torch.equal(action[:, 4], fresh[:, 0])
    assert not torch.equal(action[:, 4], chunk[:, 0, 0])
