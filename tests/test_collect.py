import json
import os

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from vlar_torchrl.envs import MetaWorldConfig, instruction_for
from vlar_torchrl.trainers.collect import CollectConfig, collect

REPO = "vlar/metaworld-demos"


def _cfg(out, **kw):
    env = MetaWorldConfig(image_size=32, max_steps=200, steps_after_success=3)
    base = dict(suite="reach,drawer-close", episodes_per_task=2, out=out, num_envs=2, env=env)
    return CollectConfig(**{**base, **kw})


def test_collect_writes_a_lerobot_dataset_that_loads_back(tmp_out):
    info = collect(_cfg(tmp_out), progress=False)
    ds = LeRobotDataset(REPO, root=tmp_out)
    assert ds.num_episodes == 4 == info["episodes"]
    assert ds.num_frames == info["frames"]
    assert ds.meta.info["codebase_version"].startswith("v3")
    episodes = ds.meta.episodes
    lengths = [int(e["length"]) for e in episodes]
    assert sum(lengths) == ds.num_frames
    assert [t["episodes"] for t in info["tasks"]] == [2, 2]
    expected_tasks = [instruction_for("reach")] * 2 + [instruction_for("drawer-close")] * 2
    assert [list(e["tasks"]) for e in episodes] == [[t] for t in expected_tasks]
    assert sum(s["frames"] for s in info["tasks"]) == ds.num_frames
    for ep in range(4):
        start, end = int(episodes[ep]["dataset_from_index"]), int(episodes[ep]["dataset_to_index"])
        first, last = ds[start], ds[end - 1]
        assert int(first["episode_index"]) == ep and int(first["frame_index"]) == 0
        assert int(last["frame_index"]) == end - start - 1
        assert first["task"] == expected_tasks[ep]
        assert first["observation.image"].shape == (3, 32, 32)
        assert first["observation.state"].shape == (39,) and first["action"].shape == (4,)
        success = torch.stack([ds[i]["next.success"] for i in range(start, end)]).reshape(-1)
        # cut shortly after the first success: 3 more steps, then the episode ends
        first_success = int(success.nonzero()[0])
        assert end - start == first_success + 1 + 3 and bool(last["next.done"])
    config = json.loads((tmp_out / "vlar" / "collect-000.json").read_text())
    assert config["config"]["episodes_per_task"] == 2
    assert not tmp_out.with_name(tmp_out.name + ".partial").exists()


def test_collect_is_seeded(tmp_path):
    collect(_cfg(tmp_path / "a", suite="reach", action_noise=0.2), progress=False)
    collect(_cfg(tmp_path / "b", suite="reach", action_noise=0.2), progress=False)
    collect(_cfg(tmp_path / "c", suite="reach", action_noise=0.2, seed=5), progress=False)
    a, b, c = (LeRobotDataset(REPO, root=tmp_path / x) for x in "abc")
    col = lambda d, k: np.stack(d.hf_dataset[k])  # noqa: E731
    assert np.array_equal(col(a, "action"), col(b, "action"))
    assert a.num_frames != c.num_frames or not np.array_equal(col(a, "action"), col(c, "action"))


def test_refuses_overwrite_and_appends(tmp_out):
    collect(_cfg(tmp_out, suite="reach"), progress=False)
    before = LeRobotDataset(REPO, root=tmp_out)
    n_before = before.num_frames
    with pytest.raises(FileExistsError, match="--append"):
        collect(_cfg(tmp_out, suite="reach"), progress=False)
    collect(_cfg(tmp_out, suite="reach,drawer-close", append=True), progress=False)
    after = LeRobotDataset(REPO, root=tmp_out)
    assert after.num_episodes == 6
    seeds = np.asarray(after.hf_dataset["episode_seed"]).reshape(-1)
    ep = np.asarray(after.hf_dataset["episode_index"]).reshape(-1)
    reach_seeds = [int(seeds[ep == i][0]) for i in range(4)]
    assert reach_seeds[:2] == [0, 1] and len(set(reach_seeds)) == 4  # new layouts appended
    # the first episodes are unchanged by the append
    assert np.array_equal(
        np.stack(after.hf_dataset["action"])[:n_before], np.stack(before.hf_dataset["action"])
    )
    assert len(list((tmp_out / "vlar").glob("collect-*.json"))) == 2


def test_append_with_other_features_is_refused(tmp_out):
    collect(_cfg(tmp_out, suite="reach"), progress=False)
    other = _cfg(tmp_out, suite="reach", append=True)
    other.env.image_size = 48
    with pytest.raises(ValueError, match="features differ.*observation.image"):
        collect(other, progress=False)
    assert LeRobotDataset(REPO, root=tmp_out).num_episodes == 2


def test_interrupted_collection_keeps_finished_tasks(tmp_out, monkeypatch):
    import vlar_torchrl.trainers.collect as mod

    calls = []
    real = mod._stage_task

    def flaky(task, *a, **k):
        calls.append(task)
        if task == "drawer-close-v3" and calls.count(task) == 1:
            raise KeyboardInterrupt
        return real(task, *a, **k)

    monkeypatch.setattr(mod, "_stage_task", flaky)
    with pytest.raises(KeyboardInterrupt):
        collect(_cfg(tmp_out), progress=False)
    assert not tmp_out.exists()
    collect(_cfg(tmp_out), progress=False)
    assert calls == ["reach-v3", "drawer-close-v3", "drawer-close-v3"]  # reach not redone
    assert LeRobotDataset(REPO, root=tmp_out).num_episodes == 4


def _columns(root):
    data = LeRobotDataset(REPO, root=root).hf_dataset
    return {k: np.stack(data[k]) for k in ("action", "observation.state", "episode_seed")}


@pytest.mark.parametrize("policy", ["expert", "crash_policy:make_policy"])
def test_workers_collect_the_same_episodes(tmp_path, policy):
    """Tasks side by side in 2 worker processes: the dataset of 1, frame for frame (the
    scripted expert's path and a policy's through TorchRL's Collector)."""
    kw = dict(action_noise=0.2) if policy == "expert" else dict(policy=policy, keep="all")
    collect(_cfg(tmp_path / "one", **kw), progress=False)
    info = collect(_cfg(tmp_path / "two", workers=2, **kw), progress=False)
    one, two = _columns(tmp_path / "one"), _columns(tmp_path / "two")
    assert info["episodes"] == 4 and [t["task"] for t in info["tasks"]] == [
        "reach-v3",
        "drawer-close-v3",
    ]
    for key in one:
        assert np.array_equal(one[key], two[key]), key
    saved = json.loads((tmp_path / "two" / "vlar" / "collect-000.json").read_text())
    assert "workers" not in saved["config"]  # not what was collected


def test_a_failing_task_in_a_worker_stops_the_collection_with_its_error(tmp_path):
    marker = tmp_path / "failed"
    args = json.dumps({"fail_task": "drawer-close-v3", "marker": str(marker)})
    cfg = _cfg(tmp_path / "out", policy="crash_policy:make_policy", policy_args=args, keep="all")
    cfg.workers = 2
    with pytest.raises(RuntimeError, match="failure of the policy factory on drawer-close-v3"):
        collect(cfg, progress=False)
    assert int(marker.read_text()) != os.getpid()  # it failed in a worker
    assert not (tmp_path / "out").exists()  # nothing half-merged
    collect(cfg, progress=False)  # the same command again finishes it
    ref = _cfg(tmp_path / "ref", policy="crash_policy:make_policy", keep="all")
    collect(ref, progress=False)
    assert np.array_equal(_columns(tmp_path / "out")["action"], _columns(ref.out)["action"])


def test_workers_must_be_positive(tmp_out):
    with pytest.raises(ValueError, match="workers must be >= 1"):
        collect(_cfg(tmp_out, workers=0), progress=False)


def test_video_mode(tmp_path):
    """A video dataset reads back everywhere images are read (read_images, the trainers),
    with a backend that works here, and its frames match the PNG dataset of the same
    layouts up to the codec's loss."""
    from vlar_torchrl.trainers.policy import TrainPolicyConfig, train_policy

    from vlar_torchrl.data import read_images, video_backend
    from vlar_torchrl.policies.visuomotor import VisuomotorConfig, VisuomotorPolicy

    video, png = tmp_path / "video", tmp_path / "png"
    collect(_cfg(video, suite="reach", episodes_per_task=2, video=True), progress=False)
    collect(_cfg(png, suite="reach", episodes_per_task=2), progress=False)
    ds = LeRobotDataset(REPO, root=video, video_backend="pyav")
    assert ds.meta.video_keys == ["observation.image"]
    assert video_backend() in ("torchcodec", "pyav")
    got = read_images(video, extra=["observation.state"])
    want = read_images(png, extra=["observation.state"])
    assert got["observation.image"].dtype == torch.uint8
    assert got["observation.image"].shape == want["observation.image"].shape
    assert torch.equal(got["observation.state"], want["observation.state"])
    assert torch.equal(got["frame_index"], want["frame_index"])
    a, b = got["observation.image"].float(), want["observation.image"].float()
    error = (a - b).abs().mean()
    assert error < 7.0  # AV1 at 32 px loses about 5.5 of 255 per pixel (PSNR about 28 dB)
    # frames out of step would differ more: 7.8 five frames apart, 9.7 ten apart
    assert error < (a[5:] - b[:-5]).abs().mean() - 1.0
    info = train_policy(
        TrainPolicyConfig(
            data=(video,),
            out=tmp_path / "policy",
            steps=4,
            checkpoint_every=2,
            policy=VisuomotorConfig(image_size=32, hidden=16),
        ),
        progress=False,
    )
    assert info["val_action_mse"] > 0
    policy = VisuomotorPolicy.from_pretrained(tmp_path / "policy")
    assert policy.config.instructions == [instruction_for("reach")]
