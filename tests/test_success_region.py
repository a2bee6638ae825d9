"""The success region's episodes: the expert with held corrections, on past success."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch
from vlar_torchrl.trainers.pipeline import Compute, PipelineConfig
from vlar_torchrl.trainers.pipeline_stages import SEEDS, pipeline_stages
from vlar_torchrl.trainers.success_region import SuccessRegionConfig

from vlar_torchrl.data import read_columns


def test_config_checks_its_options():
    with pytest.raises(ValueError, match="steps_after_success must be >= 1"):
        SuccessRegionConfig(steps_after_success=0)
    args = SuccessRegionConfig(scale=1.0, hold=3, period=5, rate=0.2).policy_args()
    assert args == {"policy": "expert", "scale": 1.0, "hold": 3, "period": 5, "rate": 0.2}
    with pytest.raises(ValueError, match="success_region_episodes_per_task must be >= 0"):
        PipelineConfig(success_region_episodes_per_task=-1)


def _stage(cfg):
    stages = {s.name: s for s in pipeline_stages(cfg, progress=False)}
    return stages.get("collect-success-region")


def test_nothing_is_collected_when_none_are_asked_for(tmp_path):
    cfg = PipelineConfig(suite="reach", out=tmp_path, success_region_episodes_per_task=0)
    assert _stage(cfg) is None
    # refused before any stage runs
    with pytest.raises(ValueError, match="needs Meta-World's scripted expert.*set it to 0"):
        replace(cfg, success_region_episodes_per_task=1, benchmark="point-mass")


def test_episodes_go_on_past_success_with_held_corrections(tmp_path):
    cfg = PipelineConfig(
        suite="reach",
        success_region_episodes_per_task=1,
        compute=Compute(num_envs=1, workers=1),
        max_steps=200,
        seed=3,
        out=tmp_path,
    )
    stage = _stage(cfg)
    assert stage.folder == tmp_path / "success-region"
    stage.run()
    out = stage.folder
    region = SuccessRegionConfig()
    saved = json.loads((out / "vlar" / "collect-000.json").read_text())["config"]
    assert saved["policy"] == "held-correction"
    assert json.loads(saved["policy_args"]) == region.policy_args()
    assert saved["seed"] == 3 + SEEDS["collect-success-region"] and saved["keep"] == "all"
    assert saved["env"]["render"] is False
    assert saved["env"]["steps_after_success"] == region.steps_after_success
    info = json.loads((out / "meta" / "info.json").read_text())
    assert "observation.image" not in info["features"]
    frames = read_columns(out, ["next.success"])
    success = frames["next.success"].reshape(-1).bool()
    first = int(torch.nonzero(success)[0])
    # the episode ends steps_after_success steps after its first success, every step labelled
    assert success.numel() == first + 1 + region.steps_after_success
    assert int(success.sum()) >= 1


def test_vlar_run_on_a_benchmark_without_the_expert_is_refused_before_any_stage(tmp_path, capsys):
    from vlar_torchrl.cli import main

    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_info:  # tyro's error for a config it cannot build
        main(["run", "--benchmark", "point-mass", "--out", str(out)])
    assert exit_info.value.code == 2
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())  # out of tyro's box
    assert "needs Meta-World's scripted expert" in err
    assert "(--success-region-episodes-per-task 0)" in err
    assert not out.exists()
