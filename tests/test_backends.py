"""Serial, process and Ray evaluation: same results, crashed workers, interrupted runs."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from vlar_torchrl.envs import MetaWorldConfig

from vlar_torchrl.evaluation import EvalConfig, evaluate, read_episodes
from vlar_torchrl.evaluation.mcap_log import iter_complete_messages

FIELDS = ("episode_seed", "success", "length", "return", "first_success_step")
TESTS = str(Path(__file__).parent)


def _cfg(out, **kw):
    base = dict(
        policy="drifting-expert",
        suite="reach,push",
        episodes=3,
        num_envs=2,
        log_images=False,
        out=out,
        env=MetaWorldConfig(render=False, max_steps=80),
    )
    return EvalConfig(**{**base, **kw})


def _episodes(out):
    key = lambda e: (e["task"], e["episode_index"])  # noqa: E731
    return sorted(read_episodes(Path(out) / "eval.mcap"), key=key)


def _actions(out):
    """Every logged action of every episode, by episode id."""
    actions = {}
    for topic, message in iter_complete_messages(Path(out) / "eval.mcap"):
        if topic == "/step":
            step = json.loads(message.data)
            actions.setdefault(step["episode"], []).append(step["action"])
    return actions


@pytest.fixture(scope="module")
def serial_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial") / "run"
    evaluate(_cfg(out), progress=False)
    return out


@pytest.mark.parametrize("backend", ["process", "ray"])
def test_backends_give_the_serial_results_episode_for_episode(serial_run, tmp_path, backend):
    out = tmp_path / backend
    result = evaluate(_cfg(out, backend=backend, workers=2), progress=False)
    assert result["overall"]["episodes"] == 6 and result["overall"]["errors"] == 0
    mine, ref = _episodes(out), _episodes(serial_run)
    assert [tuple(e[f] for f in FIELDS) for e in mine] == [tuple(e[f] for f in FIELDS) for e in ref]
    assert _actions(out) == _actions(serial_run)  # bit for bit, every step
    # more workers than jobs, one env per job: the same episodes again
    out3 = tmp_path / f"{backend}-3"
    evaluate(_cfg(out3, backend=backend, workers=3, num_envs=1), progress=False)
    assert _actions(out3) == _actions(serial_run)


def _crash_cfg(out, backend, marker):
    args = {"kill_seed": 1, "raise_seed": 2, "marker": str(marker)}
    return EvalConfig(
        policy="crash_policy:make_policy",
        policy_args=json.dumps(args),
        suite="reach",
        episodes=4,
        num_envs=2,
        backend=backend,
        workers=2,
        log_images=False,
        out=out,
        env=MetaWorldConfig(render=False, max_steps=150),
    )


@pytest.mark.parametrize("backend", ["process", "ray"])
def test_a_killed_worker_costs_only_its_episodes(tmp_path, backend):
    marker = tmp_path / "killed"
    out = tmp_path / "run"
    result = evaluate(_crash_cfg(out, backend, marker), progress=False)
    assert marker.exists()  # a worker process really was killed
    assert int(marker.read_text()) != os.getpid()
    episodes = {e["episode_index"]: e for e in read_episodes(out / "eval.mcap")}
    assert sorted(episodes) == [0, 1, 2, 3]
    # the killed wave (layouts 0, 1) is retried, each episode alone, and succeeds
    assert episodes[0]["attempts"] == episodes[1]["attempts"] == 2
    assert episodes[0]["success"] and episodes[1]["success"]
    # layout 2 fails at every attempt: recorded as failed, with the reason
    assert episodes[2]["attempts"] == 2 and not episodes[2]["success"]
    assert "simulated simulator failure on layout 2" in episodes[2]["error"]
    assert episodes[3]["success"] and "error" not in episodes[3]
    assert result["overall"]["episodes"] == 4 and result["overall"]["errors"] == 1
    assert result["overall"]["successes"] == 3


def test_serial_backend_records_a_failing_episode_and_goes_on(tmp_path):
    cfg = _crash_cfg(tmp_path / "run", "serial", tmp_path / "unused")
    cfg.policy_args = json.dumps({"raise_seed": 3})
    result = evaluate(cfg, progress=False)
    episodes = {e["episode_index"]: e for e in read_episodes(tmp_path / "run" / "eval.mcap")}
    assert "error" not in episodes[2] and episodes[2]["attempts"] == 2  # its wave was retried
    assert "RuntimeError" in episodes[3]["error"]
    assert result["tasks"]["reach-v3"]["errors"] == 1


def _count(path):
    try:
        return len(read_episodes(path))
    except FileNotFoundError:
        return 0


@pytest.mark.parametrize("backend,sig", [("process", signal.SIGKILL), ("ray", signal.SIGTERM)])
def test_interrupted_run_resumes_on_any_backend(serial_run, tmp_path, backend, sig):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "vlar_torchrl.cli", "eval", "--policy", "drifting-expert"]
    cmd += ["--suite", "reach,push", "--episodes", "3", "--num-envs", "1", "--no-log-images"]
    cmd += ["--env.no-render", "--env.max-steps", "80", "--out", str(out)]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": TESTS}
    proc = subprocess.Popen(
        cmd + ["--backend", backend, "--workers", "2"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    deadline = time.time() + 300
    while _count(out / "eval.mcap") < 2 and time.time() < deadline:
        assert proc.poll() is None, proc.stdout.read().decode()
        time.sleep(0.1)
    proc.send_signal(sig)
    proc.wait(timeout=60)
    partial = read_episodes(out / "eval.mcap")
    assert 2 <= len(partial) < 6
    # continue on the other backend: where episodes run does not change them
    other = "serial" if backend == "ray" else "ray"
    done = subprocess.run(
        cmd + ["--backend", other, "--workers", "2"],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    final = read_episodes(out / "eval.mcap")
    ids = [(e["task"], e["episode_index"]) for e in final]
    assert len(ids) == 6 and len(set(ids)) == 6  # never counted twice
    assert final[: len(partial)] == partial  # what was done is kept, not redone
    assert _actions(out) == _actions(serial_run)
    assert json.loads((out / "results.json").read_text())["overall"]["episodes"] == 6


def test_bad_backend_options():
    with pytest.raises(ValueError, match="unknown backend 'dask'"):
        EvalConfig(backend="dask").validate()
    with pytest.raises(ValueError, match="workers must be >= 1"):
        EvalConfig(backend="process", workers=0).validate()


def test_workers_share_the_cores_between_their_threads():
    from vlar_torchrl.evaluation.backends import worker_threads

    cores = len(os.sched_getaffinity(0))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2 * cores)
        assert worker_threads(1) == cores  # never more threads than cores
        assert worker_threads(cores) == 1
        assert worker_threads(4 * cores) == 1
        torch.set_num_threads(1)
        assert worker_threads(1) == 1  # nor more than this process uses
        assert worker_threads(1, per_cpu_task=True) == 1
    finally:
        torch.set_num_threads(before)
