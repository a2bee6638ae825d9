import json
import os
import signal
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory
from vlar_torchrl.envs import MetaWorldConfig

from vlar_torchrl.evaluation import EvalConfig, evaluate, read_episodes, wilson_interval
from vlar_torchrl.evaluation.mcap_log import EpisodeLogWriter


def test_wilson_interval_matches_known_values():
    lo, hi = wilson_interval(18, 20)
    assert abs(lo - 0.69897) < 1e-4 and abs(hi - 0.97213) < 1e-4
    assert wilson_interval(0, 10)[0] == 0 and wilson_interval(10, 10)[1] == 1
    with pytest.raises(ValueError):
        wilson_interval(5, 3)


def _small(out, **kw):
    env = MetaWorldConfig(image_size=32, max_steps=150)
    return EvalConfig(suite="reach,drawer-close", episodes=3, num_envs=2, out=out, env=env, **kw)


def test_eval_results_and_mcap_contents(tmp_out):
    result = evaluate(_small(tmp_out), progress=False)
    assert result["overall"]["episodes"] == 6
    assert result["tasks"]["reach-v3"]["success_rate"] == 1.0
    saved = json.loads((tmp_out / "results.json").read_text())
    assert saved["overall"] == result["overall"]
    assert json.loads((tmp_out / "config.json").read_text())["suite"] == "reach,drawer-close"

    with open(tmp_out / "eval.mcap", "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        by_topic = {}
        for schema, channel, message in reader.iter_messages():
            by_topic.setdefault(channel.topic, []).append((schema, message, None))
        decode = DecoderFactory().decoder_for("protobuf", by_topic["/camera"][0][0])
        by_topic["/camera"] = [(s, m, decode(m.data)) for s, m, _ in by_topic["/camera"]]
    summaries = [json.loads(m.data) for _, m, _ in by_topic["/episode"]]
    assert sorted((s["task"], s["episode_index"]) for s in summaries) == sorted(
        (t, e) for t in ("reach-v3", "drawer-close-v3") for e in range(3)
    )
    steps = [json.loads(m.data) for _, m, _ in by_topic["/step"]]
    assert len(steps) == sum(s["length"] for s in summaries)
    assert len(by_topic["/camera"]) == len(steps)
    # per step: the state, the camera frame and the scene's poses (/tf); per episode: its
    # summary and the scene's markers (/scene)
    assert len(by_topic["/tf"]) == len(steps) and len(by_topic["/scene"]) == len(summaries)
    assert stats.message_count == len(steps) * 3 + len(summaries) * 2
    schema, _, image = by_topic["/camera"][0]
    assert schema.name == "foxglove.CompressedImage" and image.format == "png"
    import io

    from PIL import Image

    frame = np.asarray(Image.open(io.BytesIO(image.data)))
    assert frame.shape == (32, 32, 3) and frame.std() > 5
    first = summaries[0]
    ep_steps = [s for s in steps if s["episode"] == first["episode"]]
    assert [s["step"] for s in ep_steps] == list(range(first["length"]))
    assert ep_steps[-1]["success"] == first["success"]
    assert len(ep_steps[0]["state"]) == 39 and len(ep_steps[0]["action"]) == 4
    assert abs(sum(s["reward"] for s in ep_steps) - first["return"]) < 1e-3


def test_results_do_not_depend_on_batching(tmp_path):
    a = evaluate(_small(tmp_path / "a", log_images=False), progress=False)
    b = evaluate(
        EvalConfig(**{**_small(tmp_path / "b", log_images=False).__dict__, "num_envs": 1}),
        progress=False,
    )
    key = lambda e: (e["task"], e["episode_index"])  # noqa: E731
    ea = sorted(read_episodes(tmp_path / "a" / "eval.mcap"), key=key)
    eb = sorted(read_episodes(tmp_path / "b" / "eval.mcap"), key=key)
    fields = ("episode_seed", "success", "length", "return", "first_success_step")
    assert [tuple(e[f] for f in fields) for e in ea] == [tuple(e[f] for f in fields) for e in eb]
    assert a["overall"]["successes"] == b["overall"]["successes"]


def test_existing_folder_with_other_config_is_refused(tmp_out):
    evaluate(_small(tmp_out, log_images=False), progress=False)
    with pytest.raises(FileExistsError, match="different configuration.*episodes"):
        cfg = _small(tmp_out, log_images=False)
        cfg.episodes = 2  # fewer episodes than were run: refused, nothing is dropped
        evaluate(cfg, progress=False)
    with pytest.raises(FileExistsError, match="different configuration.*seed"):
        evaluate(_small(tmp_out, log_images=False, seed=5), progress=False)
    before = read_episodes(tmp_out / "eval.mcap")
    grown = _small(tmp_out, log_images=False)
    grown.episodes = 4  # more episodes extend the run with the next layouts
    result = evaluate(grown, progress=False)
    after = read_episodes(tmp_out / "eval.mcap")
    assert after[: len(before)] == before and len(after) == 8
    assert sorted(e["episode_seed"] for e in after[len(before) :]) == [3, 3]
    assert result["overall"]["episodes"] == 8
    assert json.loads((tmp_out / "config.json").read_text())["episodes"] == 4
    foreign = tmp_out.parent / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not an evaluation run"):
        evaluate(_small(foreign), progress=False)
    assert (foreign / "notes.txt").read_text() == "mine"


def test_bad_eval_options():
    with pytest.raises(ValueError, match="unknown policy 'nope'"):
        EvalConfig(policy="nope").validate()
    with pytest.raises(ValueError, match="cannot import module"):
        EvalConfig(policy="no_such_module:f").validate()
    with pytest.raises(ValueError, match="policy_args is not valid JSON"):
        EvalConfig(policy_args="{noise").validate()
    with pytest.raises(ValueError, match="unknown task or suite"):
        EvalConfig(suite="mw-devv").validate()


def test_mcap_writer_refuses_to_overwrite(tmp_path):
    path = tmp_path / "x.mcap"
    with EpisodeLogWriter(path) as log:
        log.write_summary({"episode": "t/0", "task": "t"})
    with pytest.raises(FileExistsError):
        EpisodeLogWriter(path)
    assert len(read_episodes(path)) == 1


def _count_summaries(path):
    try:
        return len(read_episodes(path))
    except FileNotFoundError:
        return 0


def test_killed_run_is_readable_and_resumes(tmp_path):
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "vlar_torchrl.cli",
        "eval",
        "--suite",
        "reach,push",
        "--episodes",
        "6",
        "--num-envs",
        "1",
        "--env.image-size",
        "32",
        "--out",
        str(out),
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.time() + 240
    while _count_summaries(out / "eval.mcap") < 2 and time.time() < deadline:
        assert proc.poll() is None, proc.stdout.read().decode()
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = read_episodes(out / "eval.mcap")
    assert 2 <= len(partial) < 12
    # the killed file is readable with the plain mcap reader up to its last finished episode
    with open(out / "eval.mcap", "rb") as f:
        topics = []
        try:
            for _, channel, _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                topics.append(channel.topic)
        except (McapError, struct.error):
            pass  # the damaged tail of the killed run, after the last finished episode
    assert topics.count("/episode") >= len(partial)

    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    final = read_episodes(out / "eval.mcap")
    ids = [(e["task"], e["episode_index"]) for e in final]
    assert len(ids) == 12 and len(set(ids)) == 12
    assert final[: len(partial)] == partial  # what was done is kept, not redone
    results = json.loads((out / "results.json").read_text())
    assert results["overall"]["episodes"] == 12
    with open(out / "eval.mcap", "rb") as f:  # the resumed file is complete, with an index
        assert make_reader(f).get_summary().statistics.channel_message_counts


def test_resume_compares_policy_options_as_json_not_text(tmp_out):
    """The same policy options in another key order are the same run (a benchmark script
    and the CLI may write them in different orders); another value is not."""
    from vlar_torchrl.evaluation.runner import _difference

    cfg = _small(tmp_out, log_images=False)
    cfg.policy_args = json.dumps({"alpha": 0.0, "planner": "horizon"})
    saved = {**cfg.to_json(), "policy_args": json.dumps({"planner": "horizon", "alpha": 0.0})}
    assert _difference(saved, cfg) == ([], False)
    saved["policy_args"] = json.dumps({"planner": "horizon", "alpha": 0.5})
    assert _difference(saved, cfg)[0] == ["policy_args"]


def test_a_run_saved_before_an_env_option_existed_resumes_at_its_default(tmp_out):
    """A config.json written before ``render_quality`` and ``agent_pos`` existed ran at
    their defaults: it is the same run; asking for another value is not."""
    from vlar_torchrl.evaluation.runner import _difference

    cfg = _small(tmp_out, log_images=False)
    saved = cfg.to_json()
    added = ("render_quality", "agent_pos")
    saved["env"] = {k: v for k, v in saved["env"].items() if k not in added}
    assert _difference(saved, cfg) == ([], False)
    cfg.env.render_quality = "full"
    assert _difference(saved, cfg)[0] == ["env"]


def test_a_run_saved_before_an_env_option_was_removed_resumes_at_its_value_only(tmp_out):
    """A config.json written while ``state_history`` existed holds its default (0), the
    env as it still is: the same run; one that ran with another value is not."""
    from vlar_torchrl.evaluation.runner import _difference

    cfg = _small(tmp_out, log_images=False)
    saved = cfg.to_json()
    saved["env"] = {**saved["env"], "state_history": 0}
    assert _difference(saved, cfg) == ([], False)
    saved["env"]["state_history"] = 2
    assert _difference(saved, cfg)[0] == ["env"]
