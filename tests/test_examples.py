"""Every script in examples/ runs as a user runs it (a subprocess, small arguments) and
prints what it says it shows.

The learned parts the LeRobot example needs are built once for the module: two scripted
demonstrations of ``reach``, then ACT (LeRobot's trainer, offline), the progress value,
the state world model and the state rollout policy, each trained for a few steps.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image
from vlar_torchrl.envs import MetaWorldConfig
from vlar_torchrl.trainers.collect import CollectConfig, collect
from vlar_torchrl.trainers.lerobot_policy import TrainLeRobotConfig, train_lerobot
from vlar_torchrl.trainers.policy import TrainPolicyConfig, train_policy
from vlar_torchrl.trainers.value import TrainValueConfig, train_value
from vlar_torchrl.trainers.world_model import TrainWorldModelConfig, train_world_model

from vlar_torchrl.evaluation import EvalConfig, evaluate, inspect_mcap, read_episodes
from vlar_torchrl.policies.visuomotor import VisuomotorConfig

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
STEPS = 30  # optimiser steps of every tiny part


def _run(script: str, *args, timeout: float = 120) -> str:
    """Run ``examples/<script>`` with ``args``; its stdout (a failure shows its stderr)."""
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"},
    )
    assert proc.returncode == 0, f"{script} failed:\n{proc.stderr[-3000:]}"
    return proc.stdout


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    """Tiny trained parts on two demonstrations of reach: ACT, value, world model and the
    state policy that acts inside the world model (on the demonstrations here, not on ACT's
    rollouts as docs/reasoner.md does it: the example runs the same either way)."""
    root = tmp_path_factory.mktemp("examples")
    demos = root / "demos"
    env = MetaWorldConfig(max_steps=150, steps_after_success=3)
    collect(
        CollectConfig(suite="reach", episodes_per_task=2, out=demos, num_envs=2, env=env),
        progress=False,
    )
    train_lerobot(
        TrainLeRobotConfig(
            policy="act", data=demos, out=root / "act", steps=STEPS, batch_size=4,
            checkpoint_every=STEPS, log_every=STEPS, width=32, layers=1, chunk_size=8,
            n_action_steps=4,
        ),
        progress=False,
    )  # fmt: skip
    train_value(TrainValueConfig(data=demos, out=root / "value", steps=STEPS), progress=False)
    train_world_model(
        TrainWorldModelConfig(data=(demos,), out=root / "world-model", steps=STEPS),
        progress=False,
    )
    train_policy(
        TrainPolicyConfig(
            data=(demos,), out=root / "rollout-policy", steps=STEPS,
            policy=VisuomotorConfig(use_image=False, chunk_size=1),
        ),
        progress=False,
    )  # fmt: skip
    return root


def test_lerobot_reasoner_searches_in_the_learned_parts(parts):
    out = _run(
        "lerobot_reasoner.py",
        "--act", parts / "act", "--world-model", parts / "world-model",
        "--value", parts / "value", "--rollout-policy", parts / "rollout-policy",
        "--episodes", 2, "--max-steps", 24,
    )  # fmt: skip
    assert "the env provides only {'render': True}" in out  # no simulator state to search in
    assert re.search(r"ACT alone: success \[(True|False), (True|False)\] after \d+ steps", out)
    assert re.search(r"reasoner: success \[(True|False), (True|False)\]", out)
    found = re.search(r"(\d+) searches, a correction chosen in (\d+), .* kept in (\d+)", out)
    searches, corrections, kept = map(int, found.groups())
    assert searches == 6  # 2 episodes of 24 steps, a decision every H = 8 steps
    assert corrections + kept == searches


def test_reasoner_in_a_collector():
    out = _run(
        "reasoner_collector.py", "--frames-per-batch", 32, "--total-frames", 64, "--max-steps", 40
    )
    batches = re.findall(r"batch \d: 32 frames of \(2, 16\), (\d+) searches", out)
    assert len(batches) == 2 and all(int(n) > 0 for n in batches)
    assert "collected 64 frames" in out


def test_reasoner_rollout_compares_base_and_reasoner():
    out = _run("reasoner_rollout.py", "--task", "reach", "--episodes", 2, "--max-steps", 24)
    assert re.search(r"base: success \d+% over 2 layouts", out)
    assert re.search(r"reasoner: success \d+% over 2 layouts", out)
    assert re.search(r"6 searches, \d+ ms per search", out)


def test_expert_rollout_writes_its_strip(tmp_path):
    strip = tmp_path / "strip.png"
    out = _run("expert_rollout.py", "--task", "reach", "--num-envs", 1, "--out", strip)
    assert "seed 0:" in out and "restored the saved state exactly" in out
    assert Image.open(strip).size == (8 * 96, 96)  # eight 96 px frames, left to right


def test_read_run_prints_episodes_and_searches(tmp_path):
    run = tmp_path / "run"
    env = MetaWorldConfig(render=False, max_steps=24)
    evaluate(EvalConfig(policy="reasoner", suite="reach", episodes=2, out=run, env=env))
    out = _run("read_run.py", run, "--show", 2)
    episodes = read_episodes(run / "eval.mcap")
    assert len(episodes) == 2
    for episode in episodes:
        outcome = "success" if episode["success"] else "failure"
        searches = -(-episode["length"] // 8)  # a decision every H = 8 steps
        line = f"{episode['episode']}: {outcome} in {episode['length']} steps, {searches} searches"
        assert line in out
    assert len(re.findall(r"^  step +\d+: chose child \d+ of 8, Q ", out, re.M)) == 4
    total = inspect_mcap(run)["search"]["searches"]
    assert f"all: {total} searches" in out and total == sum(-(-e["length"] // 8) for e in episodes)

    base = tmp_path / "base"
    evaluate(EvalConfig(policy="expert", suite="reach", episodes=1, out=base, env=env))
    out = _run("read_run.py", base / "eval.mcap")
    assert "reach-v3/0: " in out and "no searches" in out
