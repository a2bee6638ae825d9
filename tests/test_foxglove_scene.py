"""The 3D scene, the wall-clock timeline and the Foxglove layout of evaluation logs."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from envs.metaworld_env import make_env
from envs.metaworld_scene import quaternion_order, scene_poses


@pytest.mark.parametrize(
    "task, frame",
    [("push-v3", ("geom", "objGeom")), ("basketball-v3", ("body", "bsktball"))],
)
def test_object_pose_matches_mujoco(task, frame):
    """The object's pose read from the state is MuJoCo's, in either quaternion order."""
    env = make_env(task, render=False)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    states = [td["observation", "state"].double().numpy()]
    for _ in range(15):
        td["action"] = torch.rand(4, generator=gen) * 2 - 1
        td = env.step(td)["next"]
        states.append(td["observation", "state"].double().numpy())
    poses = scene_poses(task, np.stack(states))
    kind, name = frame
    element = env.sim.data.geom(name) if kind == "geom" else env.sim.data.body(name)
    expected = element.xmat.reshape(3, 3)
    got = Rotation.from_quat(poses["object"][-1, 3:]).as_matrix()
    # the state is float32: rotations agree to its precision
    assert np.abs(got - expected).max() < 1e-4
    assert np.allclose(poses["object"][-1, :3], element.xpos, atol=1e-5)
    assert np.allclose(poses["hand"][-1, :3], env.sim.data.body("hand").xpos, atol=1e-5)
    assert quaternion_order(task) == ("xyzw" if kind == "geom" else "wxyz")


def test_scene_poses_refuses_other_states():
    with pytest.raises(ValueError, match=r"\[T, 39\]"):
        scene_poses("reach-v3", np.zeros((3, 6)))


def _messages(path):
    from mcap_protobuf.decoder import DecoderFactory

    decoders, by_topic = DecoderFactory(), {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.message_encoding == "protobuf":
                value = decoders.decoder_for("protobuf", schema)(message.data)
            else:
                value = json.loads(message.data)
            by_topic.setdefault(channel.topic, []).append((message.log_time, value))
    return by_topic


def test_vlar_eval_writes_the_scene_on_a_wall_clock_timeline(tmp_path):
    """Through ``vlar eval``: /tf poses equal the benchmark's scene poses of /step's
    states, /scene marks each frame once per episode, and the timeline starts now."""
    from envs.point_mass import PointMassBenchmark
    from vlar_torchrl.cli import main

    out = tmp_path / "pm"
    before = time.time_ns()
    args = ["eval", "--benchmark", "point-mass", "--policy", "expert", "--suite", "point-reach"]
    main([*args, "--episodes", "2", "--env.max-steps", "12", "--out", str(out)])
    topics = _messages(out / "eval.mcap")
    steps = topics["/step"]
    assert before <= min(t for t, _ in steps) <= time.time_ns()
    by_episode = {}
    for stamp, step in steps:
        by_episode.setdefault(step["episode"], []).append((stamp, step))
    transforms = dict(topics["/tf"])
    for episode in by_episode.values():
        stamps = [s for s, _ in episode]
        assert np.diff(stamps).tolist() == [50_000_000] * (len(stamps) - 1)  # 20 Hz
        states = np.array([step["state"] for _, step in episode])
        expected = PointMassBenchmark().scene_poses("point-reach", states)
        for t, stamp in enumerate(stamps):
            got = {tf.child_frame_id: tf for tf in transforms[stamp].transforms}
            assert set(got) == {"mass", "goal"}
            for frame, pose in expected.items():
                tf = got[frame]
                assert tf.parent_frame_id == "world"
                xyz = [tf.translation.x, tf.translation.y, tf.translation.z]
                assert np.allclose(xyz, pose[t, :3])
    scenes = topics["/scene"]
    assert len(scenes) == 2  # one per episode, at its first step
    assert all({e.id for e in update.entities} == {"mass", "goal"} for _, update in scenes)
    assert all(e.frame_locked for _, update in scenes for e in update.entities)


def test_resumed_log_keeps_its_times_and_continues(tmp_path):
    from vlar_torchrl.evaluation import EpisodeLogWriter

    path = tmp_path / "run.mcap"
    poses = {"hand": np.tile([0.1, 0.2, 0.3, 0, 0, 0, 1.0], (3, 1))}

    def episode(log, i):
        log.write_episode(
            {"episode": f"t/{i}", "task": "t", "episode_index": i},
            states=np.zeros((3, 2)),
            actions=np.zeros((3, 1)),
            rewards=np.zeros(3),
            successes=np.zeros(3, bool),
            poses=poses,
        )

    with EpisodeLogWriter(path, start_ns=5_000_000_000, step_ns=10) as log:
        episode(log, 0)
    first = _messages(path)
    assert [t for t, _ in first["/tf"]] == [5_000_000_000, 5_000_000_010, 5_000_000_020]
    with EpisodeLogWriter(path, resume=True, step_ns=10) as log:
        episode(log, 1)
    second = _messages(path)

    def raw(entries):
        return [(t, m.SerializeToString()) for t, m in entries]

    assert raw(second["/tf"][:3]) == raw(first["/tf"])
    assert second["/tf"][3][0] == 5_000_000_020 + 500_000_000  # after the gap
    with pytest.raises(ValueError, match="frame 'hand' must be finite"):
        with EpisodeLogWriter(tmp_path / "bad.mcap") as log:
            poses["hand"][1, 0] = float("nan")
            episode(log, 0)
    with pytest.raises(ValueError, match="step_ns"):
        EpisodeLogWriter(tmp_path / "other.mcap", step_ns=0)
