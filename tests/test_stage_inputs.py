"""A stage's folder is not reused once a trained part it ran with has changed."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file
from vlar_torchrl.trainers.stage_inputs import (
    check_stage_inputs,
    fingerprint,
    parts_of,
    settings_of,
)


def _part(folder, value: float):
    folder.mkdir(parents=True, exist_ok=True)
    save_file({"w": torch.full((3,), value)}, str(folder / "model.safetensors"))
    (folder / "config.json").write_text(json.dumps({"metrics": {"loss": value}}))
    return folder


def test_parts_are_the_folders_the_options_name(tmp_path):
    model = _part(tmp_path / "wm", 1.0)
    policy = _part(tmp_path / "policy", 2.0)
    options = {
        "world_model": str(model),
        "base_args": {"path": str(policy)},
        "value": "oracle",
        "horizon": {"value_weight": 0.5},
    }
    assert parts_of(options) == {"world_model": str(model), "base_args.path": str(policy)}
    # a list is a setting
    listed = {"world_model": str(model), "suite": ["reach", "push"]}
    assert settings_of(listed) == {"suite": ["reach", "push"]}


def test_the_fingerprint_follows_the_weights_not_the_logs(tmp_path):
    model = _part(tmp_path / "wm", 1.0)
    before = fingerprint(model)
    (model / "config.json").write_text(json.dumps({"metrics": {"loss": 9.0}}))
    assert fingerprint(model) == before
    _part(model, 1.5)
    assert fingerprint(model) != before


def test_a_stage_whose_part_changed_is_refused_until_moved_aside(tmp_path):
    model = _part(tmp_path / "world-model", 1.0)
    stage = tmp_path / "eval-reasoner-learned"
    options = {"world_model": str(model), "horizon": {"value_weight": 0.5}}
    check_stage_inputs(tmp_path, "eval-reasoner-learned", stage, options)  # starts afresh
    record = json.loads((tmp_path / "inputs" / "eval-reasoner-learned.json").read_text())
    assert record["parts"]["world_model"] == {"path": str(model), "sha256": fingerprint(model)}
    assert record["settings"] == {"horizon.value_weight": 0.5}
    stage.mkdir()
    check_stage_inputs(tmp_path, "eval-reasoner-learned", stage, options)  # resumes
    _part(model, 2.0)  # trained again into the same folder
    with pytest.raises(FileExistsError, match=r"world_model \(.*world-model\) changed.*Move"):
        check_stage_inputs(tmp_path, "eval-reasoner-learned", stage, options)
    # another part named in its place is a change too
    other = _part(tmp_path / "other", 3.0)
    with pytest.raises(FileExistsError, match="world_model"):
        check_stage_inputs(tmp_path, "eval-reasoner-learned", stage, {"world_model": str(other)})
    # a part the options no longer name, or name anew, is named as such
    with pytest.raises(FileExistsError, match=r"world_model \(.*\) is no longer among"):
        check_stage_inputs(tmp_path, "eval-reasoner-learned", stage, {"horizon": {}})
    extra = {**options, "value": str(other)}
    with pytest.raises(FileExistsError, match=r"value \(.*other\) is new to this run's"):
        check_stage_inputs(tmp_path, "eval-reasoner-learned", stage, extra)
    # another option (not a part) is a change too, named with both values
    margin = {**options, "horizon": {"value_weight": 0.5, "min_improvement": 0.05}}
    with pytest.raises(FileExistsError, match=r"min_improvement was '\(unset\)', is now 0.05"):
        check_stage_inputs(tmp_path, "eval-reasoner-learned", stage, margin)
    stage.rename(tmp_path / "aside")
    check_stage_inputs(tmp_path, "eval-reasoner-learned", stage, options)  # afresh
    stage.mkdir()
    check_stage_inputs(tmp_path, "eval-reasoner-learned", stage, options)


def test_a_record_made_before_the_options_were_recorded_checks_the_parts_only(tmp_path):
    model = _part(tmp_path / "world-model", 1.0)
    stage = tmp_path / "collect-search-episodes"
    stage.mkdir()
    (tmp_path / "inputs").mkdir()
    old = {"world_model": {"path": str(model), "sha256": fingerprint(model)}}
    (tmp_path / "inputs" / "collect-search-episodes.json").write_text(json.dumps(old))
    options = {"world_model": str(model), "horizon": {"min_improvement": 0.05}}
    check_stage_inputs(tmp_path, "collect-search-episodes", stage, options)
    _part(model, 2.0)
    with pytest.raises(FileExistsError, match="changed"):
        check_stage_inputs(tmp_path, "collect-search-episodes", stage, options)


def test_a_folder_made_before_the_record_is_not_checked(tmp_path):
    model = _part(tmp_path / "world-model", 1.0)
    stage = tmp_path / "eval-reasoner-learned"
    stage.mkdir()
    check_stage_inputs(tmp_path, "eval-reasoner-learned", stage, {"world_model": str(model)})
    assert not (tmp_path / "inputs").exists()


def test_rollout_policy_episodes_of_another_rollout_policy_are_refused(tmp_path, capsys):
    from types import SimpleNamespace

    from vlar_torchrl.trainers.imagination import collect_rollout_policy_episodes

    out = tmp_path / "rollout-policy-episodes"
    policy = _part(tmp_path / "rollout-policy", 1.0)
    rollout = {"rollout_policy": "visuomotor", "rollout_policy_args": {"path": str(policy)}}
    cfg = SimpleNamespace(rollout_policy_episodes_per_task=2)

    # the record of the collection, as a first run leaves it
    first = {"policy": "visuomotor", "policy_args": rollout["rollout_policy_args"]}
    check_stage_inputs(tmp_path, "collect-rollout-policy-episodes", out, first)
    (out / "meta").mkdir(parents=True)
    (out / "meta" / "info.json").write_text("{}")
    assert collect_rollout_policy_episodes(cfg, rollout, out, progress=False) == out
    assert "exists, skipping" in capsys.readouterr().out
    _part(policy, 2.0)  # the rollout policy trained again into its folder
    with pytest.raises(FileExistsError, match=r"policy_args.path .* changed since"):
        collect_rollout_policy_episodes(cfg, rollout, out, progress=False)
