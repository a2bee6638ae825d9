"""Faults and bad inputs around `vlar eval` and `vlar inspect` (issue 18): two runs on one
folder, Ctrl-C, a failed start, NaN in results.json, damaged MCAP files, a corrupt
config.json, and seeded resets through TorchRL transforms and batched envs."""

import json
import math
import os
import random
import re
import shutil
import signal
import struct
import subprocess
import sys
import time

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, InitTracker, RewardSum, SerialEnv, StepCounter, TransformedEnv
from vlar_torchrl.envs import MetaWorldConfig, make_env

from vlar_torchrl.cli import main
from vlar_torchrl.evaluation import EvalConfig, evaluate, inspect_mcap, read_episodes
from vlar_torchrl.evaluation.mcap_log import DamagedLogError, check_log
from vlar_torchrl.evaluation.runner import RunInProgressError, output_lock
from vlar_torchrl.policies import DriftingExpert, ScriptedExpert

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}


def _cfg(out, **kw):
    env = kw.pop("env", MetaWorldConfig(image_size=32, max_steps=10))
    return EvalConfig(suite="reach,push", episodes=2, num_envs=1, out=out, env=env, **kw)


def _strict_json(text: str):
    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


# ------------------------------------------------------------------ 1. two runs, Ctrl-C
def test_second_run_on_the_same_folder_is_refused_at_once(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "vlar_torchrl.cli", "eval", "--suite", "reach"]
    cmd += ["--episodes", "5000", "--num-envs", "1", "--env.max-steps", "10"]
    cmd += ["--env.no-render", "--no-log-images", "--out", str(out)]
    first = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 240
        while not (out / "config.json").exists():  # written under the lock
            assert first.poll() is None, first.stderr.read().decode()
            assert time.time() < deadline
            time.sleep(0.2)
        second = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=120)
        assert first.poll() is None  # the first run is still going
        assert second.returncode == 2, second.stdout + second.stderr
        assert f"{out} is in use by another evaluation (pid {first.pid})" in second.stderr
        assert "Traceback" not in second.stderr
    finally:
        first.send_signal(signal.SIGKILL)  # a crash: the OS releases the lock
        first.wait()
    with output_lock(out):  # free again
        with pytest.raises(RunInProgressError, match=f"pid {os.getpid()}"):
            with output_lock(out):
                pass
    read_episodes(out / "eval.mcap")  # the killed run's file reads


def test_interrupt_before_the_first_reset_ends_without_a_traceback(tmp_path, monkeypatch, capsys):
    import vlar_torchrl.evaluation.episodes as episodes

    def interrupted(*args, **kwargs):  # Ctrl-C while the batched env has not started
        raise KeyboardInterrupt

    monkeypatch.setattr(episodes, "run_episodes", interrupted)
    out = tmp_path / "run"
    argv = ["eval", "--suite", "reach", "--episodes", "1", "--env.max-steps", "10"]
    argv += ["--env.image-size", "32", "--out", str(out)]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "interrupted; run the same command again" in err
    assert "closed environment" not in err
    monkeypatch.undo()
    assert main(argv) == 0  # the lock went with the interrupted run
    assert len(read_episodes(out / "eval.mcap")) == 1


@pytest.mark.parametrize("delay", [6.0])
def test_ctrl_c_of_a_parallel_env_run_ends_without_a_traceback(tmp_path, delay):
    """A terminal's Ctrl-C (SIGINT to the whole process group) while ``ParallelEnv``
    workers start or run: exit 130 with the resume hint, no worker traceback, and the
    same command then finishes the run."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "vlar_torchrl.cli", "eval", "--suite", "reach"]
    cmd += ["--episodes", "2", "--num-envs", "2", "--parallel", "--env.max-steps", "30"]
    cmd += ["--env.image-size", "16", "--no-log-images", "--out", str(out)]
    run = subprocess.Popen(
        cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )
    time.sleep(delay)
    if run.poll() is None:
        os.killpg(run.pid, signal.SIGINT)
    err = run.communicate(timeout=120)[1].decode()
    assert "Traceback" not in err, err
    assert run.returncode in (0, 130), err
    if run.returncode == 130:
        assert "interrupted" in err
    again = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "Traceback" not in again.stderr
    assert len(read_episodes(out / "eval.mcap")) == 2


# ------------------------------------------------------------------ 2. a failed start
def test_a_run_that_finished_no_episode_does_not_block_its_correction(tmp_path, capsys):
    out = tmp_path / "run"
    bad = _cfg(out, policy="crash_policy:make_policy", policy_args='{"fail_build": true}')
    with pytest.raises(RuntimeError, match="fail_build"):  # fails in its first job
        evaluate(bad, progress=False)
    assert (out / "config.json").exists() and read_episodes(out / "eval.mcap") == []
    (out / "eval.mcap.tmp").write_bytes(b"partial")  # as a kill during a rewrite leaves
    capsys.readouterr()
    fixed = _cfg(out, policy="crash_policy:make_policy")
    result = evaluate(fixed, progress=False)
    err = capsys.readouterr().err.strip().splitlines()
    assert [line for line in err if "replacing" in line] == [
        f"vlar: {out} holds no finished episode (its run, with another configuration, "
        "stopped before its first); replacing it with this run"
    ]
    assert result["overall"]["episodes"] == 4 and not (out / "eval.mcap.tmp").exists()
    assert json.loads((out / "config.json").read_text())["policy_args"] == "{}"
    # with finished episodes, another configuration is still refused
    with pytest.raises(FileExistsError, match="different configuration.*seed"):
        evaluate(_cfg(out, policy="crash_policy:make_policy", seed=3), progress=False)


@pytest.mark.parametrize(
    "policy, args, message",
    [
        (
            "drifting-expert",
            {"foo": 1},
            "unknown option 'foo' of policy 'drifting-expert': "
            "the valid ones are drift, noise_std, seed, position_drift",
        ),
        (
            "expert",
            {"noise_std": "x"},
            "policy 'expert': option 'noise_std' must be a number, got 'x'",
        ),
        ("drifting-expert", {"drift": "big"}, "option 'drift' must be a number"),
        ("reasoner", {"alpha": "high"}, "option 'alpha' must be a number or null"),
        ("reasoner", {"base_args": {"foo": 1}}, "unknown option 'foo' of policy 'drifting-expert'"),
        (
            "crash_policy:make_policy",
            {"no_such_option": 1},
            "unknown option "
            "'no_such_option' of policy 'crash_policy:make_policy': the valid ones are "
            "kill_seed, raise_seed, marker, fail_build",
        ),
    ],
)
def test_bad_policy_args_are_named_before_any_run_starts(tmp_path, capsys, policy, args, message):
    """An unknown key or a wrong type in --policy-args, of any policy (the scripted ones,
    the reasoner's base, a factory by import path), is one line naming it, exit 2, and
    nothing is written: it used to be a traceback from inside the first job."""
    out = tmp_path / "run"
    code = main(
        [
            "eval",
            "--policy",
            policy,
            "--policy-args",
            json.dumps(args),
            "--suite",
            "reach",
            "--episodes",
            "1",
            "--out",
            str(out),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err, err
    assert not out.exists()


def test_policy_args_from_a_yaml_or_json_file(tmp_path, capsys):
    """``--policy-args FILE`` (JSON or YAML) gives the options of the inline JSON: the run
    stores the options themselves, so the inline form resumes it; a missing or broken
    file is named."""
    options = {"drift": 0.2, "noise_std": 0.05, "seed": 3}
    (tmp_path / "drift.yaml").write_text("drift: 0.2\nnoise_std: 0.05\nseed: 3\n")
    (tmp_path / "drift.json").write_text(json.dumps(options))
    common = ["--suite", "reach", "--env.max-steps", "20", "--env.image-size", "32"]
    out = tmp_path / "run"
    for episodes, args in ((1, str(tmp_path / "drift.yaml")), (2, json.dumps(options))):
        code = main(
            [
                "eval",
                "--policy",
                "drifting-expert",
                "--policy-args",
                args,
                "--episodes",
                str(episodes),
                "--out",
                str(out),
                *common,
            ]
        )
        assert code == 0, capsys.readouterr().err
    saved = json.loads((out / "config.json").read_text())
    assert json.loads(saved["policy_args"]) == options
    assert len(read_episodes(out / "eval.mcap")) == 2  # the inline form extended it
    again = tmp_path / "again"
    code = main(
        [
            "eval",
            "--policy",
            "drifting-expert",
            "--policy-args",
            "@" + str(tmp_path / "drift.json"),
            "--episodes",
            "2",
            "--out",
            str(again),
            *common,
        ]
    )
    assert code == 0

    def outcomes(run):
        return [(e["episode"], e["length"], e["return"]) for e in read_episodes(run / "eval.mcap")]

    assert outcomes(out) == outcomes(again)  # the same drift, noise and seed
    (tmp_path / "bad.yaml").write_text("alpha: [1, 2\n")
    for path, message in (
        (tmp_path / "missing.yaml", "cannot read the options file"),
        (tmp_path / "bad.yaml", "is not valid YAML"),
    ):
        capsys.readouterr()
        code = main(
            [
                "eval",
                "--policy",
                "drifting-expert",
                "--policy-args",
                str(path),
                "--episodes",
                "1",
                "--out",
                str(tmp_path / "x"),
                *common,
            ]
        )
        err = capsys.readouterr().err
        assert code == 2 and message in err and str(path) in err and "Traceback" not in err
        assert not (tmp_path / "x").exists()


# ------------------------------------------------------------------ 3. NaN
def test_results_json_is_strict_json(tmp_path):
    out = tmp_path / "run"
    cfg = _cfg(out, policy="crash_policy:make_policy", policy_args='{"raise_seed": 0}')
    cfg.suite, cfg.episodes = "reach", 1  # its only episode fails: no length, no speed
    result = evaluate(cfg, progress=False)
    assert result["overall"]["errors"] == 1 and math.isnan(result["overall"]["mean_length"])
    saved = _strict_json((out / "results.json").read_text())
    assert saved["overall"]["mean_length"] is None
    assert saved["overall"]["steps_per_second"] is None
    assert saved["overall"]["episodes"] == 1 and saved["overall"]["successes"] == 0


# ------------------------------------------------------------------ 4. damaged MCAP
@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("finished") / "run"
    evaluate(_cfg(out), progress=False)
    return out


def _damaged_copy(finished_run, tmp_path, how):
    out = tmp_path / how
    shutil.copytree(finished_run, out)
    path = out / "eval.mcap"
    data = bytearray(path.read_bytes())
    if how == "half":
        data = data[: len(data) // 2]
    else:  # 2000 flipped bytes
        rng = random.Random(0)
        for i in rng.sample(range(8, len(data)), 2000):  # past the magic: still MCAP
            data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    return out


@pytest.mark.parametrize("how", ["half", "flipped"])
def test_damaged_mcap_is_reported_and_not_resumed(finished_run, tmp_path, how, capsys):
    out = _damaged_copy(finished_run, tmp_path, how)
    path = out / "eval.mcap"
    assert main(["inspect", str(out)]) == 3
    captured = capsys.readouterr()
    assert f"warning: {path} is damaged" in captured.out
    assert "--allow-damaged" in captured.err
    assert main(["inspect", str(out), "--allow-damaged"]) == 0
    assert f"warning: {path} is damaged" in capsys.readouterr().out
    summary = inspect_mcap(out)
    readable = summary["episodes"]
    assert readable < 4 and summary["damage"]
    assert summary["warning"].startswith(f"{path} is damaged")
    assert f"{readable} finished episode(s) could be read" in summary["warning"]

    before = path.read_bytes()
    with pytest.raises(
        DamagedLogError, match=f"{re.escape(str(path))} is damaged.*mv {re.escape(str(path))}"
    ):
        evaluate(_cfg(out), progress=False)
    assert path.read_bytes() == before  # nothing re-run, nothing rewritten
    shutil.move(path, out / "eval.mcap.damaged")  # the fix the message gives
    assert evaluate(_cfg(out), progress=False)["overall"]["episodes"] == 4


def test_a_killed_runs_unfinished_tail_still_resumes(finished_run, tmp_path):
    out = tmp_path / "killed"
    shutil.copytree(finished_run, out)
    (out / "results.json").unlink()  # a killed run never wrote it
    path = out / "eval.mcap"
    data = path.read_bytes()
    boundaries, offset = [], 8  # between records: where a kill after an fsync lands
    while data[offset] != 0x02:  # up to the footer
        offset += 9 + struct.unpack_from("<Q", data, offset + 1)[0]
        boundaries.append(offset)
    cuts = range(len(data) // 3, len(data) - 8, max(1, len(data) // 40))
    for cut in [*boundaries, *cuts]:
        path.write_bytes(data[:cut])  # a prefix: what a kill -9 leaves
        assert check_log(path).damage is None, cut
    path.write_bytes(data[: len(data) // 2])
    kept = read_episodes(path)
    assert evaluate(_cfg(out), progress=False)["overall"]["episodes"] == 4
    assert read_episodes(path)[: len(kept)] == kept
    assert check_log(path).closed and check_log(path).damage is None


# ------------------------------------------------------------------ 5. corrupt config.json
def test_a_corrupt_config_json_is_named(finished_run, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(finished_run, out)
    (out / "config.json").write_text('{"policy": "expert", ')
    with pytest.raises(ValueError, match=f"{re.escape(str(out / 'config.json'))} cannot be read"):
        evaluate(_cfg(out), progress=False)
    argv = ["eval", "--suite", "reach,push", "--episodes", "2", "--num-envs", "1"]
    argv += ["--env.max-steps", "10", "--env.image-size", "32", "--out", str(out)]
    assert main(argv) == 2
    assert str(out / "config.json") in capsys.readouterr().err
    (out / "eval.mcap").unlink()  # no finished episode left: the folder is replaced
    assert main(argv) == 0


# ------------------------------------------------------------------ 6. transforms
def _expert_episode(env, task, seed, steps=25, batch=None):
    bs = [] if batch is None else [batch]
    seeds = torch.tensor([seed], dtype=torch.int64)
    if batch is not None:
        seeds = torch.arange(seed, seed + batch, dtype=torch.int64).reshape(batch, 1)
    start = env.reset(TensorDict({"episode_seed": seeds}, batch_size=bs))
    return env.rollout(steps, ScriptedExpert(task), tensordict=start, auto_reset=False)


def test_transforms_and_serial_env_honour_seeded_resets():
    kw = dict(render=False, max_steps=25, return_sim_state=True)
    bare = make_env("push", **kw)
    reference = [_expert_episode(bare, "push", s) for s in (3, 4)]
    transformed = TransformedEnv(
        make_env("push", **kw), Compose(InitTracker(), StepCounter(), RewardSum())
    )
    serial = TransformedEnv(SerialEnv(2, lambda: make_env("push", **kw)), InitTracker())
    got = [_expert_episode(transformed, "push", 3), _expert_episode(transformed, "push", 4)]
    batched = _expert_episode(serial, "push", 3, batch=2)
    got += [batched[0], batched[1]]
    for ep, ref in zip(got, reference + reference):
        assert (ep["episode_seed"] == ref["episode_seed"]).all()
        assert torch.equal(ep["action"], ref["action"])  # action for action
        assert torch.equal(ep["next", "observation", "state"], ref["next", "observation", "state"])
    reward_sum = got[0]["next", "episode_reward"][-1]
    assert torch.allclose(reward_sum, reference[0]["next", "reward"].sum(0))

    # an exact state restores through the transforms too
    saved = reference[0]["next", "sim_state"][9]
    restored = transformed.reset(TensorDict({"sim_state": saved}))
    assert torch.equal(
        restored["observation", "state"], reference[0]["next", "observation", "state"][9]
    )
    # automatic resets inside a rollout still draw fresh layouts
    transformed.set_seed(0)
    run = transformed.rollout(60, ScriptedExpert("push"), break_when_any_done=False)
    assert len(set(run["episode_seed"].reshape(-1).tolist())) >= 2
    for env in (bare, transformed, serial):
        env.close()


def test_the_reasoner_through_transforms_and_serial_env_matches_the_bare_env():
    """The reasoner (horizon search on the simulator world model, oracle value) driven
    through ``TransformedEnv(InitTracker, StepCounter, RewardSum)`` and through
    ``SerialEnv`` + ``InitTracker`` runs the seeded layouts of the bare env, action for
    action."""
    from vlar_torchrl.components import make_reasoner_policy

    kw = dict(render=False, max_steps=20, return_sim_state=True)
    tiny = {"horizon": 2, "continuation": 2, "num_children": 3, "num_expansions": 1}
    options = {"horizon": {**tiny, "max_depth": 1}}

    def episode(env, seed, batch=None):
        reasoner = make_reasoner_policy("push", env, **options)
        bs = [] if batch is None else [batch]
        seeds = torch.tensor([seed]) if batch is None else torch.arange(seed, seed + batch)
        seeds = seeds.reshape(*bs, 1) if batch is not None else seeds
        start = env.reset(TensorDict({"episode_seed": seeds}, batch_size=bs))
        return env.rollout(12, reasoner, tensordict=start, auto_reset=False)

    bare = make_env("push", **kw)
    reference = [episode(bare, s) for s in (3, 4)]
    transformed = TransformedEnv(
        make_env("push", **kw), Compose(InitTracker(), StepCounter(), RewardSum())
    )
    serial = TransformedEnv(SerialEnv(2, lambda: make_env("push", **kw)), InitTracker())
    got = [episode(transformed, 3), episode(transformed, 4)]
    batched = episode(serial, 3, batch=2)
    got += [batched[0], batched[1]]
    for ep, ref in zip(got, reference + reference):
        assert (ep["episode_seed"] == ref["episode_seed"]).all()
        assert torch.equal(ep["action"], ref["action"])  # action for action
        assert torch.equal(ep["next", "observation", "state"], ref["next", "observation", "state"])
    # the search ran, and moved the actions off its base's (the drifting expert alone)
    alone = bare.rollout(
        12,
        DriftingExpert("push"),
        tensordict=bare.reset(TensorDict({"episode_seed": torch.tensor([3])})),
        auto_reset=False,
    )
    assert not torch.equal(reference[0]["action"], alone["action"])
    assert torch.allclose(
        got[0]["next", "episode_reward"][-1], reference[0]["next", "reward"].sum(0)
    )
    for env in (bare, transformed, serial):
        env.close()
