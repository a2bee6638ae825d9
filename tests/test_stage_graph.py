"""The pipeline's one reuse rule: a stage is reused only if its options and the
fingerprints of its inputs match its record; otherwise refused before anything runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from vlar_torchrl.trainers.stage_graph import (
    Stage,
    StaleStageError,
    fingerprint,
    plan,
    record_start,
)


def _weights(folder: Path, value: float) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    save_file({"w": torch.full((4,), value)}, str(folder / "model.safetensors"))


def _trained(name: str, folder: Path, demos: Path, options: dict, weight: float) -> Stage:
    return Stage(
        name,
        folder,
        inputs=(("demos", demos),),
        options=options,
        run=lambda: _weights(folder, weight),
    )


def _graph(out: Path, steps: int = 10, seed: int = 0, eval_episodes: int = 1):
    """demos (external) -> policy -> eval; policy -> value -> eval."""
    demos, policy, value, ev = out / "demos", out / "policy", out / "value", out / "eval"
    return [
        Stage("collect", demos, external=True),
        _trained("train-policy", policy, demos, {"steps": steps}, steps),
        _trained("train-value", value, demos, {"seed": seed}, seed),
        Stage(
            "eval",
            ev,
            inputs=(("policy", policy), ("value", value)),
            options={"episodes": eval_episodes},
            grows=("episodes",),
            run=lambda: ev.mkdir(exist_ok=True),
        ),
    ]


def _run(out: Path, stages) -> list[str]:
    actions = []
    for stage, action in plan(stages, out):
        actions.append(action)
        if action in ("run", "resume") and stage.run is not None:
            record_start(out, stage)
            stage.run()
    return actions


@pytest.fixture
def run(tmp_path):
    out = tmp_path / "run"
    (out / "demos" / "meta").mkdir(parents=True)
    (out / "demos" / "meta" / "info.json").write_text(json.dumps({"total_episodes": 2}))
    assert _run(out, _graph(out)) == ["reuse", "run", "run", "run"]
    return out


def test_a_finished_run_is_reused_and_an_evaluation_grows(run):
    assert _run(run, _graph(run)) == ["reuse", "reuse", "reuse", "resume"]
    # more evaluation episodes: the evaluation resumes, nothing is refused
    assert _run(run, _graph(run, eval_episodes=5)) == ["reuse", "reuse", "reuse", "resume"]


def test_a_changed_option_is_refused_naming_it_and_every_folder_made_from_it(run):
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*") if p.is_file()}
    with pytest.raises(StaleStageError) as err:
        plan(_graph(run, steps=50), run)
    message = str(err.value)
    assert message.startswith("[train-policy]") and "steps was 10, is now 50" in message
    # the fix names the stage's folder and the evaluation made from it, not the value
    assert str(run / "policy") in message and str(run / "eval") in message
    assert str(run / "value") not in message.split("make them again:")[1]
    assert {p: p.stat().st_mtime_ns for p in run.rglob("*") if p.is_file()} == before


def test_a_changed_input_is_refused_downstream(run):
    _weights(run / "value", 7.0)  # trained again by hand into the same folder
    with pytest.raises(StaleStageError, match=r"\[eval\] .*value .* changed since"):
        plan(_graph(run), run)


def test_a_damaged_input_is_named_as_damaged(run):
    weights = run / "policy" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:20])  # truncated
    damaged = r"policy is damaged: .*model.safetensors is corrupt or truncated"
    with pytest.raises(StaleStageError, match=damaged):
        plan(_graph(run), run)


def test_an_input_made_again_refuses_the_stages_made_from_the_old_one(run, tmp_path):
    (run / "policy").rename(tmp_path / "old-policy")
    with pytest.raises(StaleStageError, match=r"\[eval\] .*policy .* is made again by this run"):
        plan(_graph(run), run)


def test_a_folder_without_a_record_is_refused(run):
    (run / "stages" / "train-value.json").unlink()
    with pytest.raises(StaleStageError, match=r"\[train-value\] .* does not record what made"):
        plan(_graph(run), run)


def test_a_missing_external_input_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"\[collect\] .*demos does not exist"):
        plan(_graph(tmp_path / "empty"), tmp_path / "empty")


def test_the_fingerprint_follows_a_datasets_meta_and_a_parts_weights(tmp_path):
    data = tmp_path / "data"
    (data / "meta").mkdir(parents=True)
    (data / "meta" / "info.json").write_text("{}")
    (data / "data.parquet").write_text("frames")
    first = fingerprint(data)
    (data / "data.parquet").write_text("other frames, same meta")
    assert fingerprint(data) == first
    (data / "meta" / "info.json").write_text('{"total_episodes": 3}')
    assert fingerprint(data) != first
    part = tmp_path / "part"
    _weights(part, 1.0)
    weights = fingerprint(part)
    (part / "metrics.json").write_text("{}")
    assert fingerprint(part) == weights  # logs beside the weights do not count
    _weights(part, 2.0)
    assert fingerprint(part) != weights
