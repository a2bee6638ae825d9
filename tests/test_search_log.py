"""Search trees in the MCAP logs: planner frames, search records, /search topics, inspect.

Real reasoner episodes on reach (simulator world model that renders, oracle value, a
tiny search), written with EpisodeLogWriter and read back with the MCAP reader."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env, make_env

from envs.benchmark import MetaWorldBenchmark
from vlar_torchrl.cli import main
from vlar_torchrl.evaluation import (
    EpisodeLogWriter,
    export_strip,
    format_inspect,
    inspect_mcap,
    run_episodes,
    search_records,
)
from vlar_torchrl.evaluation.inspect_run import STRIP_WIDTH
from vlar_torchrl.evaluation.mcap_log import iter_complete_messages
from vlar_torchrl.evaluation.search_log import (
    CHILD_WIDTH,
    IMAGINED_WIDTH,
    TILE_PAD,
    crop_frame,
    display_width,
    label_height,
)
from vlar_torchrl.policies import ScriptedExpert, load_policy_factory
from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.reasoner import ReasonerConfig, VLAReasoner
from vlar_torchrl.search import MCTSConfig, MCTSPlanner
from vlar_torchrl.values import OracleRewardValue
from vlar_torchrl.world_models import SimulatorWorldModel

LAYOUT = Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json"
SIZE = 32  # camera and imagined frames
K = 3
SEARCH = dict(num_samples=16, num_children=K, max_depth=2, record_images="children")
ALPHA = 0.6
MAX_STEPS = 30


def _world_env():
    return make_env(
        "reach",
        render=True,
        image_size=SIZE,
        return_sim_state=True,
        terminate_on_success=True,
        steps_after_success=0,
    )


def _env(n, max_steps=MAX_STEPS):
    cfg = MetaWorldConfig(render=True, image_size=SIZE, return_sim_state=True, max_steps=max_steps)
    return make_batched_env("reach", n, cfg)


def _prior():
    points = torch.rand(400, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    return KDEPrior(points)


@pytest.fixture(scope="module")
def episodes():
    """Two reasoner episodes, searching every other step, with imagined frames."""
    env = _env(2)
    base = load_policy_factory("drifting-expert")("reach", env)
    reasoner = VLAReasoner(
        base,
        _prior(),
        SimulatorWorldModel(_world_env, pool_size=2),
        OracleRewardValue(reward_scale=10.0),
        ReasonerConfig(alpha=ALPHA, search_every=2, search=MCTSConfig(**SEARCH)),
    )
    trajectories = run_episodes(env, reasoner, [0, 1], MAX_STEPS)
    env.close()
    return trajectories


def _summary(traj, index, policy="reasoner"):
    success = traj.get(("next", "success")).reshape(-1)
    return {
        "episode": f"reach-v3/{index}",
        "task": "reach-v3",
        "episode_index": index,
        "success": bool(success.any()),
        "length": int(traj.shape[0]),
        "policy": policy,
    }


def _write(log, traj, index, search=True, policy="reasoner"):
    log.write_episode(
        _summary(traj, index, policy),
        states=traj.get(("observation", "state")).numpy(),
        actions=traj.get("action").numpy(),
        rewards=traj.get(("next", "reward")).reshape(-1).numpy(),
        successes=traj.get(("next", "success")).reshape(-1).numpy(),
        images=traj.get(("observation", "image")).numpy(),
        search=search_records(traj) if search else None,
        poses=MetaWorldBenchmark().scene_poses("reach-v3", traj.get(("observation", "state"))),
    )


def _read_topics(path):
    by_topic = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        decoders = DecoderFactory()
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            entry = {"schema": schema.name, "encoding": channel.message_encoding, "msg": message}
            if channel.message_encoding == "protobuf":
                entry["image"] = decoders.decoder_for("protobuf", schema)(message.data)
            by_topic.setdefault(channel.topic, []).append(entry)
    return by_topic


def _png(image) -> np.ndarray:
    assert image.format == "png"
    return np.asarray(Image.open(io.BytesIO(image.data)).convert("RGB"))


@pytest.fixture(scope="module")
def run_dir(episodes, tmp_path_factory):
    folder = tmp_path_factory.mktemp("reasoner_run")
    with EpisodeLogWriter(folder / "eval.mcap") as log:
        for i, traj in enumerate(episodes):
            _write(log, traj, i)
    return folder


# ---------------------------------------------------------------------- planner
def test_planner_records_the_frames_it_is_asked_for():
    root = _world_env().reset().unsqueeze(0)
    root["reasoner", "proposal"] = torch.zeros(1, 4)
    world_model = SimulatorWorldModel(_world_env())
    shapes = {}
    for mode in ("none", "chosen", "children"):
        planner = MCTSPlanner(
            world_model,
            OracleRewardValue(),
            MCTSConfig(**{**SEARCH, "record_images": mode}),
            prior=_prior(),
        )
        stats = planner(root.clone())["reasoner", "search"]
        empty = planner.empty_stats(1)
        assert set(stats.keys()) == set(empty.keys())
        for key in stats.keys():
            assert stats[key].shape == empty[key].shape and stats[key].dtype == empty[key].dtype
        shapes[mode] = {k: tuple(v.shape) for k, v in stats.items() if "image" in k}
    assert shapes["none"] == {}
    assert shapes["chosen"] == {"chosen_image": (1, 3, SIZE, SIZE)}
    assert shapes["children"] == {
        "chosen_image": (1, 3, SIZE, SIZE),
        "child_image": (1, K, 3, SIZE, SIZE),
    }
    assert stats["chosen_image"].dtype == torch.uint8
    assert torch.equal(stats["child_image"][0, stats["chosen"][0]], stats["chosen_image"][0])
    # a world model without frames records none, whatever the option
    blind = SimulatorWorldModel(make_env("reach", render=False, return_sim_state=True))
    planner = MCTSPlanner(blind, OracleRewardValue(), MCTSConfig(**SEARCH), prior=_prior())
    assert planner.image_shape is None
    assert not any("image" in k for k in planner.empty_stats(1).keys())
    with pytest.raises(ValueError, match="record_images must be one of"):
        MCTSConfig(record_images="all").validate()


# ---------------------------------------------------------------------- records
def test_records_match_the_trajectory(episodes):
    for traj in episodes:
        records = search_records(traj)
        searched = traj["reasoner", "searched"]
        assert [r["step"] for r in records] == searched.nonzero().squeeze(1).tolist()
        assert 0 < len(records) < traj.shape[0]  # every other step
        stats = traj["reasoner", "search"]
        for r in records:
            t, chosen = r["step"], r["chosen"]
            assert chosen == int(stats["chosen"][t]) and not r["fallback"] and chosen >= 0
            assert r["expansions"] == 2 and r["decision"] == int(traj["reasoner", "decision"][t])
            assert [c["q"] for c in r["children"]] == pytest.approx(stats["child_q"][t].tolist())
            assert [c["value"] for c in r["children"]] == pytest.approx(
                stats["child_value"][t].tolist()
            )
            assert [c["index"] for c in r["children"]] == list(range(K))
            vla = torch.tensor(r["vla_action"])
            assert torch.equal(vla, traj["reasoner", "proposal"][t].float())
            search = torch.tensor(r["search_action"])
            assert torch.equal(search, stats["child_action"][t, chosen])
            executed = torch.tensor(r["executed_action"])
            assert torch.equal(executed, traj["action"][t])
            # eq. 1, clipped to the action bounds
            injected = (ALPHA * vla + (1 - ALPHA) * search).clamp(-1, 1)
            assert torch.allclose(executed, injected, atol=1e-6)
            assert r["imagined"].dtype == np.uint8 and r["imagined"].shape == (3, SIZE, SIZE)
            assert np.array_equal(r["imagined"], stats["chosen_image"][t].numpy())
            assert r["children_images"].shape == (K, 3, SIZE, SIZE)
            assert np.array_equal(r["children_images"][chosen], r["imagined"])
            assert r["model_time_s"] + r["value_time_s"] <= r["time_s"]
    assert search_records(episodes[0].exclude("reasoner")) == []


def test_imagined_frames_are_the_simulators_render(episodes):
    traj = episodes[1]
    records = search_records(traj)
    env = _world_env()
    for r in (records[0], records[-1]):
        root = traj["sim_state"][r["step"]]
        for j, child in enumerate(r["children"]):
            obs = env.reset(TensorDict({"sim_state": root}, batch_size=[]))
            action = torch.tensor(child["action"], dtype=torch.float32)
            frame = env.step(obs.set("action", action))["next", "observation", "image"]
            assert np.array_equal(frame.numpy(), r["children_images"][j])
            if j == r["chosen"]:
                assert np.array_equal(frame.numpy(), r["imagined"])
    env.close()


# ---------------------------------------------------------------------- MCAP
def test_search_topics_round_trip(episodes, run_dir):
    topics = _read_topics(run_dir / "eval.mcap")
    records = {i: search_records(traj) for i, traj in enumerate(episodes)}
    total = sum(len(r) for r in records.values())
    assert len(topics["/search"]) == total
    assert len(topics["/search/imagined"]) == total
    assert len(topics["/search/children"]) == total
    assert topics["/search"][0]["schema"] == "vlar.Search"
    assert topics["/search"][0]["encoding"] == "json"
    assert topics["/search/imagined"][0]["schema"] == "foxglove.CompressedImage"
    step_time = {}
    for entry in topics["/step"]:
        step = json.loads(entry["msg"].data)
        step_time[step["episode"], step["step"]] = entry["msg"].log_time

    scale = display_width(SIZE, IMAGINED_WIDTH) // SIZE
    child_px = display_width(SIZE, CHILD_WIDTH)
    for n, (entry, imagined, children) in enumerate(
        zip(topics["/search"], topics["/search/imagined"], topics["/search/children"])
    ):
        msg = json.loads(entry["msg"].data)
        index = int(msg["episode"].split("/")[1])
        record = records[index][[r["step"] for r in records[index]].index(msg["step"])]
        stamp = step_time[msg["episode"], msg["step"]]
        assert entry["msg"].log_time == imagined["msg"].log_time == stamp
        assert msg["chosen"] == record["chosen"] and msg["fallback"] is False
        assert [c["q"] for c in msg["children"]] == pytest.approx(
            [c["q"] for c in record["children"]]
        )
        assert msg["chosen_q"] == pytest.approx(record["children"][record["chosen"]]["q"])
        assert msg["executed_action"] == pytest.approx(record["executed_action"])
        assert msg["image_shape"] == [3, SIZE, SIZE]
        assert "imagined" not in msg and "children_images" not in msg
        # the imagined PNG: the frame enlarged `scale` times, exact, text under it
        picture = _png(imagined["image"])
        width = SIZE * scale
        assert picture.shape == (width + 2 * TILE_PAD + label_height(2), width + 2 * TILE_PAD, 3)
        frame = crop_frame(picture, (3, SIZE, SIZE), width=width)
        assert np.array_equal(frame, record["imagined"])
        # the children PNG: K tiles side by side, the chosen one framed in orange
        tiles = _png(children["image"])
        tile_w = child_px + 2 * TILE_PAD
        assert tiles.shape[1] == K * tile_w
        for j in range(K):
            tile = tiles[:, j * tile_w : (j + 1) * tile_w]
            frame = crop_frame(tile, (3, SIZE, SIZE), width=child_px)
            assert np.array_equal(frame, record["children_images"][j])
            orange = tuple(tile[0, 0]) == (255, 160, 0)
            assert orange == (j == record["chosen"])
        if n > 3:
            break


def test_resume_keeps_the_search_topics(episodes, tmp_path):
    path = tmp_path / "eval.mcap"
    with EpisodeLogWriter(path) as log:
        _write(log, episodes[0], 0)
    first = _read_topics(path)
    with EpisodeLogWriter(path, resume=True) as log:
        _write(log, episodes[1], 1)
    topics = _read_topics(path)
    counts = [len(search_records(t)) for t in episodes]
    for topic in ("/search", "/search/imagined", "/search/children"):
        assert len(first[topic]) == counts[0]
        assert len(topics[topic]) == sum(counts)
        kept = [e["msg"].data for e in topics[topic][: counts[0]]]
        assert kept == [e["msg"].data for e in first[topic]]
    assert [t for t, _ in iter_complete_messages(path)][-1] == "/episode"


def test_write_episode_refuses_records_of_another_episode(episodes, tmp_path):
    records = search_records(episodes[0])
    records[-1] = {**records[-1], "step": episodes[0].shape[0] + 5}
    with EpisodeLogWriter(tmp_path / "x.mcap") as log:
        with pytest.raises(ValueError, match="search record of step"):
            log.write_episode(
                _summary(episodes[0], 0),
                states=np.zeros((episodes[0].shape[0], 39)),
                actions=np.zeros((episodes[0].shape[0], 4)),
                rewards=np.zeros(episodes[0].shape[0]),
                successes=np.zeros(episodes[0].shape[0], bool),
                search=records,
            )


# ---------------------------------------------------------------------- inspect
def _expected_statistics(records):
    times = np.array([r["time_s"] for r in records])
    spreads = [
        max(c["q"] for c in r["children"]) - min(c["q"] for c in r["children"]) for r in records
    ]
    return {
        "searches": len(records),
        "mean": times.mean(),
        "median": float(np.median(times)),
        "p95": float(np.percentile(times, 95)),
        "model_share": sum(r["model_time_s"] for r in records) / times.sum(),
        "value_share": sum(r["value_time_s"] for r in records) / times.sum(),
        "fallback": sum(r["fallback"] for r in records) / len(records),
        "proposal": sum(r["chosen"] == 0 for r in records) / len(records),
        "spread": float(np.mean(spreads)),
        "change": float(
            np.mean([math.dist(r["executed_action"], r["vla_action"]) for r in records])
        ),
    }


def test_inspect_summary_equals_the_records(episodes, run_dir):
    records = [r for t in episodes for r in search_records(t)]
    expected = _expected_statistics(records)
    summary = inspect_mcap(run_dir)  # the run folder: its eval.mcap
    successes = sum(bool(t["next", "success"].any()) for t in episodes)
    assert summary["episodes"] == 2 and summary["successes"] == successes
    assert summary["tasks"] == {
        "reach-v3": {"episodes": 2, "successes": successes, "success_rate": successes / 2}
    }
    search = summary["search"]
    assert search["searches"] == expected["searches"] and search["episodes"] == 2
    assert search["time_s"]["mean"] == pytest.approx(expected["mean"])
    assert search["time_s"]["median"] == pytest.approx(expected["median"])
    assert search["time_s"]["p95"] == pytest.approx(expected["p95"])
    assert search["model_time_share"] == pytest.approx(expected["model_share"])
    assert search["value_time_share"] == pytest.approx(expected["value_share"])
    assert 0.5 < search["model_time_share"] < 1.0  # the simulator dominates
    assert search["fallback_rate"] == expected["fallback"] == 0.0
    assert search["proposal_chosen_rate"] == pytest.approx(expected["proposal"])
    assert search["mean_q_spread"] == pytest.approx(expected["spread"])
    assert search["mean_q_spread"] > 0
    assert search["mean_action_change"] == pytest.approx(expected["change"])
    assert search["with_images"] == expected["searches"]
    one = inspect_mcap(run_dir / "eval.mcap", episode="reach-v3/1")
    assert one["search"]["searches"] == len(search_records(episodes[1]))
    text = format_inspect(summary)
    assert f"searches (all episodes): {expected['searches']} in 2 episode(s)" in text
    assert f"{100 * expected['fallback']:.1f}%" in text


def test_strip_shows_real_and_imagined_frames(episodes, run_dir, tmp_path):
    records = search_records(episodes[0])
    out = export_strip(
        run_dir, "reach-v3/0", tmp_path / "figs" / "strip.png", every=2, max_frames=3
    )
    strip = np.asarray(Image.open(out).convert("RGB"))
    picked = records[::2][:3]
    tile_w = STRIP_WIDTH + 2 * TILE_PAD
    tile_h = STRIP_WIDTH + 2 * TILE_PAD + label_height(2)
    assert strip.shape == (2 * tile_h, len(picked) * tile_w, 3) and len(picked) == 3
    for i, r in enumerate(picked):
        real = strip[:tile_h, i * tile_w : (i + 1) * tile_w]
        imagined = strip[tile_h:, i * tile_w : (i + 1) * tile_w]
        camera = episodes[0]["observation", "image"][r["step"]].numpy()
        assert np.array_equal(crop_frame(real, (3, SIZE, SIZE), width=STRIP_WIDTH), camera)
        assert np.array_equal(
            crop_frame(imagined, (3, SIZE, SIZE), width=STRIP_WIDTH), r["imagined"]
        )
    # every=1 and the default episode (the first that searched)
    out = export_strip(run_dir / "eval.mcap", None, tmp_path / "all.png", every=1, max_frames=50)
    assert Image.open(out).size == (len(records) * tile_w, 2 * tile_h)


def test_inspect_errors(episodes, run_dir, tmp_path):
    with pytest.raises(FileNotFoundError, match="no MCAP file"):
        inspect_mcap(tmp_path / "missing.mcap")
    with pytest.raises(FileNotFoundError, match="without eval.mcap"):
        inspect_mcap(tmp_path)
    (tmp_path / "notes.mcap").write_text("not a log")
    with pytest.raises(ValueError, match="not an MCAP file"):
        inspect_mcap(tmp_path / "notes.mcap")
    with pytest.raises(ValueError, match=r"unknown episode 'reach-v3/9'.*reach-v3/0, reach-v3/1"):
        export_strip(run_dir, "reach-v3/9", tmp_path / "s.png")
    with pytest.raises(ValueError, match="unknown episode"):
        inspect_mcap(run_dir, episode="push-v3/0")
    with pytest.raises(ValueError, match="every must be >= 1"):
        export_strip(run_dir, "reach-v3/0", tmp_path / "s.png", every=0)

    # an expert run: no /search at all
    env = _env(1, max_steps=10)
    (expert,) = run_episodes(env, ScriptedExpert("reach"), [0], 10)
    env.close()
    path = tmp_path / "expert.mcap"
    with EpisodeLogWriter(path) as log:
        _write(log, expert, 0, search=False, policy="expert")
    summary = inspect_mcap(path)
    assert summary["episodes"] == 1 and summary["search"] is None
    assert "not a reasoner run (policy: expert)" in format_inspect(summary)
    with pytest.raises(ValueError, match="not a reasoner run"):
        export_strip(path, "reach-v3/0", tmp_path / "s.png")
    with pytest.raises(ValueError, match="not a reasoner run"):
        export_strip(path, None, tmp_path / "s.png")
    assert not (tmp_path / "s.png").exists()


def test_vlar_inspect_command(run_dir, tmp_path, capsys):
    strip = tmp_path / "strip.png"
    argv = ["inspect", str(run_dir / "eval.mcap"), "--episode", "reach-v3/1"]
    assert main(argv + ["--strip", str(strip), "--every", "3"]) == 0
    out = capsys.readouterr().out
    assert "searches (episode reach-v3/1)" in out and f"strip: {strip}" in out
    assert Image.open(strip).size[1] == 2 * (STRIP_WIDTH + 2 * TILE_PAD + label_height(2))
    assert main(["inspect", str(tmp_path / "none.mcap")]) == 2
    assert "no MCAP file" in capsys.readouterr().err


def _decoded(path):
    """topic -> decoded messages (protobuf messages, JSON dicts) of an MCAP file."""
    return {
        topic: [
            (e["msg"].log_time, e["image"] if "image" in e else json.loads(e["msg"].data))
            for e in entries
        ]
        for topic, entries in _read_topics(path).items()
    }


def _layout_paths(config):
    """(topic, field path) of every topic and message path the layout names."""
    named = []
    for panel in config["configById"].values():
        if "imageMode" in panel:
            named.append((panel["imageMode"]["imageTopic"], None))
        for topic in panel.get("topics", {}):
            named.append((topic, None))
        for path in panel.get("paths", []):
            topic, _, field = path["value"].partition(".")
            named.append((topic, field))
        if "topicPath" in panel:
            named.append((panel["topicPath"], None))
    return named


def _panels(tree):
    if isinstance(tree, str):
        return [tree]
    return _panels(tree["first"]) + _panels(tree["second"])


def _field(message, path):
    """The values at a Foxglove message path like ``children[:].q`` of a JSON message."""
    values = [message]
    for part in path.split("."):
        name, many = (part[:-3], True) if part.endswith("[:]") else (part, False)
        values = [v[name] for v in values]
        if many:
            values = [item for v in values for item in v]
    return values


def test_foxglove_layout_names_only_what_a_reasoner_run_writes(run_dir):
    """Every topic of docs/foxglove-layout.json is in a reasoner run's MCAP, every plotted
    path reads numbers from its messages, and every panel is placed in the layout."""
    config = json.loads(LAYOUT.read_text())
    assert sorted(_panels(config["layout"])) == sorted(config["configById"])
    topics = _decoded(run_dir / "eval.mcap")
    named = _layout_paths(config)
    assert {t for t, _ in named} >= {"/camera", "/search/imagined", "/tf", "/scene", "/search"}
    for topic, field in named:
        assert topic in topics, f"the layout names {topic}, which the run does not write"
        if field:
            values = [v for _, m in topics[topic] for v in _field(m, field)]
            numbers = [v for v in values if v is not None]
            assert numbers and all(isinstance(v, (int, float)) for v in numbers), (topic, field)
    followed = config["configById"]["3D!scene"]["followTf"]
    assert all(tf.parent_frame_id == followed for _, m in topics["/tf"] for tf in m.transforms)
