"""The main job's pipeline end to end, on a tiny configuration: one run, whose stages the
tests below read, reuse, and change."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from vlar_torchrl.trainers.pipeline import Compute, PipelineConfig, TrainingSteps, run_pipeline
from vlar_torchrl.trainers.pipeline_stages import SEEDS, pipeline_stages
from vlar_torchrl.trainers.stage_graph import StaleStageError

from vlar_torchrl.data import read_columns
from vlar_torchrl.policies.visuomotor import VisuomotorPolicy

TINY = dict(
    suite="reach",
    demos_per_task=2,
    eval_episodes=1,
    max_steps=30,
    rollouts_per_task=2,  # one held out by the rollout policy's training
    rollout_policy_episodes_per_task=2,
    success_region_episodes_per_task=1,
    search_episodes_per_task=1,
    steps=TrainingSteps(policy=30, value=50, world_model=50, rollout_policy=30),
    compute=Compute(num_envs=1, workers=1, backend="serial", train_threads=1),
    # the horizon search, tiny: the visuomotor base reads images no world model here
    # renders, so a state policy distilled from its rollouts acts in its place
    reasoner_args=json.dumps({"horizon": {"horizon": 2, "continuation": 2, "num_children": 2}}),
)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One finished run of every default stage: its config, folder and report."""
    cfg = PipelineConfig(**TINY, out=tmp_path_factory.mktemp("pipeline") / "main")
    threads = torch.get_num_threads()
    report = run_pipeline(cfg, progress=False)
    assert torch.get_num_threads() == threads  # train_threads only while it runs
    return cfg, Path(cfg.out), report


def _files(folder: Path) -> dict:
    return {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def _policy_args(out: Path, stage: str) -> dict:
    config = json.loads((out / stage / "results.json").read_text())["config"]
    return json.loads(config["policy_args"])


def test_every_stage_makes_its_part(run):
    cfg, out, report = run
    policy = VisuomotorPolicy.from_pretrained(out / "policy")
    assert policy.config.instructions == ["Reach a goal position"]
    rollouts = read_columns(out / "rollouts", ["action"])
    assert rollouts["episode_index"].unique().numel() == 2
    assert rollouts["action"].shape[0] == 60  # the base policy's own 30-step episodes
    for stage in ("eval-base", "eval-reasoner", "eval-reasoner-learned"):
        result = json.loads((out / stage / "results.json").read_text())
        assert result["overall"]["episodes"] == 1
        assert result["env_used"]["render"] is True  # the visuomotor base needs images
        assert report[stage] == result["overall"]
    learned = _policy_args(out, "eval-reasoner-learned")
    # the model trained again with the search's own episodes, named for what it is
    assert learned["world_model"] == str(out / "world-model-retrained")
    assert learned["base"] == "visuomotor" and learned["value"] == str(out / "value")
    assert learned["rollout_policy_args"] == {"path": str(out / "rollout-policy")}
    simulator = _policy_args(out, "eval-reasoner")
    assert "world_model" not in simulator and simulator["rollout_policy"] == "visuomotor"
    distilled = VisuomotorPolicy.from_pretrained(out / "rollout-policy")
    assert not distilled.config.use_image and ("observation", "image") not in distilled.in_keys
    # the rollout policy's own episodes, collected without rendering, train the world model
    info = json.loads((out / "rollout-policy-episodes" / "meta" / "info.json").read_text())
    assert "observation.image" not in info["features"]

    def trained_on(name):
        return json.loads((out / name / "train_world_model_config.json").read_text())["data"]

    names = ["demos", "rollouts", "rollout-policy-episodes", "success-region"]
    assert trained_on("world-model") == [str(out / n) for n in names]
    assert trained_on("world-model-retrained") == [
        str(out / n) for n in names + ["search-episodes"]
    ]
    # the expert across the success region, without rendering, past its first success
    region = json.loads((out / "success-region" / "vlar" / "collect-000.json").read_text())
    assert region["config"]["policy"] == "held-correction"
    assert region["config"]["env"]["render"] is False
    assert region["config"]["env"]["steps_after_success"] == 40
    # the reasoner's own episodes, searched with the first model, on layouts of their own
    searched = json.loads((out / "search-episodes" / "vlar" / "collect-000.json").read_text())
    assert searched["config"]["policy"] == "reasoner"
    assert json.loads(searched["config"]["policy_args"])["world_model"] == str(out / "world-model")
    # every stage's layouts from the one table of seeds; every evaluation on the same ones
    for stage, folder in (
        ("collect-search-episodes", "search-episodes"),
        ("collect-success-region", "success-region"),
        ("collect-rollouts", "rollouts"),
    ):
        saved = json.loads((out / folder / "vlar" / "collect-000.json").read_text())
        assert saved["config"]["seed"] == cfg.seed + SEEDS[stage]
    evaluations = ("eval-expert", "eval-base", "eval-reasoner", "eval-reasoner-learned")
    seeds = {
        json.loads((out / s / "results.json").read_text())["config"]["seed"] for s in evaluations
    }
    assert seeds == {cfg.seed + SEEDS["eval"]}
    table = (out / "comparison.txt").read_text()
    assert "simulator+value" in table and "learned wm+value" in table
    assert "eval-reasoner-learned vs base, paired by layout" in table
    assert report["report"] == str(out / "report" / "report.md")
    assert (out / "report" / "success_by_task.png").is_file()
    assert (
        json.loads((out / "value" / "config.json").read_text())["metrics"]["rollouts"]["episodes"]
        == 2
    )
    # every stage recorded what made it
    records = {p.stem for p in (out / "stages").glob("*.json")}
    assert records == {s.name for s in pipeline_stages(cfg)}


def test_a_finished_run_is_reused_whole_however_its_folder_is_named(run, capsys, monkeypatch):
    cfg, out, report = run
    before = (out / "pipeline.json").read_text()
    monkeypatch.chdir(out.parent)
    capsys.readouterr()
    # named relative now, and with more workers: what a stage makes is the same
    more_workers = Compute(num_envs=1, workers=2, backend="serial", train_threads=1)
    again = run_pipeline(replace(cfg, out=Path(out.name), compute=more_workers), progress=False)
    lines = capsys.readouterr().out.splitlines()
    for stage in pipeline_stages(cfg):
        if not stage.name.startswith("eval-"):
            assert f"[{stage.name}] reused {stage.folder} (same options and inputs)" in lines
    assert again["eval-base"] == report["eval-base"]  # resumed: nothing to add
    assert json.loads((out / "pipeline.json").read_text())["seed"] == json.loads(before)["seed"]


@pytest.mark.parametrize(
    "change, stage, said",
    [
        (
            {"steps": TrainingSteps(policy=30, value=60, world_model=50, rollout_policy=30)},
            "train-value",
            "steps.value was 50, is now 60",
        ),
        ({"rollouts_per_task": 3}, "collect-rollouts", "rollouts_per_task was 2, is now 3"),
        ({"demos_per_task": 3}, "collect", "demos_per_task was 2, is now 3"),
        (
            {"simulator_continuation": "base"},
            "eval-reasoner",
            "simulator_continuation was 'rollout-policy', is now 'base'",
        ),
        ({"seed": 1}, "collect", "seed was 0, is now 1"),
        # the batch of environments can change a learned policy's episodes
        (
            {"compute": Compute(num_envs=2, workers=1, backend="serial", train_threads=1)},
            "collect",
            "num_envs was 1, is now 2",
        ),
    ],
)
def test_a_changed_option_is_refused_before_anything_is_written(run, change, stage, said):
    cfg, out, _ = run
    before = _files(out)
    with pytest.raises(StaleStageError) as err:
        run_pipeline(replace(cfg, **change), progress=False)
    message = str(err.value)
    assert message.startswith(f"[{stage}]") and said in message
    assert "move these folders aside" in message
    assert _files(out) == before  # nothing written, nothing deleted: pipeline.json either


def test_a_changed_early_stage_names_every_folder_made_from_it(run):
    cfg, out, _ = run
    with pytest.raises(StaleStageError) as err:
        run_pipeline(replace(cfg, rollouts_per_task=3), progress=False)
    folders = str(err.value).split("make them again: ")[1].split(", ")
    made_from_rollouts = [
        "rollouts",
        "rollout-policy",
        "rollout-policy-episodes",
        "value",
        "world-model",
        "search-episodes",
        "world-model-retrained",
        "eval-reasoner",
        "eval-reasoner-learned",
    ]
    assert folders == [str(out / name) for name in made_from_rollouts]


def test_a_part_made_again_refuses_what_was_made_from_the_old_one(run, tmp_path):
    cfg, out, _ = run
    copy = tmp_path / "main"
    shutil.copytree(out, copy)
    moved = replace(cfg, out=copy)
    with pytest.raises(StaleStageError, match="stages/train-value.json"):
        (copy / "stages" / "train-value.json").rename(tmp_path / "record.json")
        run_pipeline(moved, progress=False)  # a folder whose record is gone
    (tmp_path / "record.json").rename(copy / "stages" / "train-value.json")
    shutil.move(copy / "value", tmp_path / "old-value")
    with pytest.raises(StaleStageError, match=r"\[collect-search-episodes\] .*value .* made again"):
        run_pipeline(moved, progress=False)
    assert not (copy / "value").exists()  # refused before the value was trained again


def test_a_second_run_shares_the_demonstrations_and_adds_columns_later(run, tmp_path):
    cfg, out, _ = run
    second = replace(
        cfg,
        demos=out / "demos",
        base_policy="drifting-expert",  # reads the state: no policy or rollout policy
        out=tmp_path / "second",
        success_region_episodes_per_task=0,
        search_episodes_per_task=0,
        evaluations=("eval-reasoner-oracle", "eval-base"),  # in the pipeline's order
    )
    assert second.evaluations == ("eval-base", "eval-reasoner-oracle")
    first = run_pipeline(second, progress=False)
    assert not (tmp_path / "second" / "demos").exists()
    assert not (tmp_path / "second" / "eval-expert").exists() and "eval-reasoner" not in first
    oracle = _policy_args(tmp_path / "second", "eval-reasoner-oracle")
    assert oracle["value"] == "oracle" and "world_model" not in oracle
    assert "paired eval-reasoner-oracle" in first
    # a later run with another column adds it on the same layouts, the rest reused
    more = run_pipeline(replace(second, evaluations=("eval-base", "eval-reasoner")), progress=False)
    assert more["train-value"] == {"out": str(tmp_path / "second" / "value"), "reused": True}
    assert more["eval-base"] == first["eval-base"]
    assert (tmp_path / "second" / "eval-reasoner" / "results.json").is_file()
    # the shared demonstrations are an input: rewritten, they are not silently reused
    record = json.loads((tmp_path / "second" / "stages" / "fit-prior.json").read_text())
    assert record["inputs"]["demos"]["path"] == str(out / "demos")
    with pytest.raises(FileNotFoundError, match=r"\[collect\] .*nothing does not exist"):
        run_pipeline(replace(second, demos=tmp_path / "nothing"), progress=False)


def test_the_options_are_checked_before_anything_is_written(tmp_path, capsys):
    from vlar_torchrl.cli import main

    out = tmp_path / "run"
    for argv, said in (
        (["--eval-episodes", "0"], "eval_episodes must be >= 1"),
        (["--suite", "not-a-task"], "not-a-task"),
        (["--reasoner-args", '{"horizon": {"horizn": 2}}'], "horizn"),
        (["--evaluations", "eval-reasoner"], "eval-base among them"),
    ):
        try:  # tyro's exit for a config it cannot build, or the run's own exit status
            code = main(["run", "--out", str(out), *argv])
        except SystemExit as exit_info:
            code = exit_info.code
        assert code == 2, argv
        err = " ".join(capsys.readouterr().err.replace("│", " ").split())
        assert said in err, (argv, err)
        assert not out.exists()


def test_every_pipeline_option_has_its_own_help_entry():
    # tyro reads `vlar run --help` from the Attributes sections; a field without an entry
    # of its own there shows a stray comment or nothing at all
    for config in (PipelineConfig, TrainingSteps, Compute):
        missing = [
            f.name
            for f in dataclasses.fields(config)
            if not re.search(rf"^ {{8}}{f.name}:", config.__doc__, re.M)
        ]
        assert not missing, f"{config.__name__}'s Attributes lack entries for {missing}"
    assert len(dataclasses.fields(PipelineConfig)) <= 20


def test_the_bases_that_see_the_camera_get_a_rollout_policy():
    # neither world model renders, so under the horizon search a base that reads the
    # camera (the visuomotor BC, LeRobot's ACT) needs a distilled state policy inside it
    from vlar_torchrl.trainers.look_ahead import reads_frames

    assert reads_frames("visuomotor", {"path": "x"}) and reads_frames("lerobot", {"path": "x"})
    assert not reads_frames("drifting-expert", {}) and not reads_frames("expert", {})
    names = [s.name for s in pipeline_stages(PipelineConfig(base_policy="drifting-expert"))]
    assert "train-rollout-policy" not in names and "train-policy" not in names
    paper = PipelineConfig(reasoner_args='{"planner": "paper"}')
    assert "train-rollout-policy" not in [s.name for s in pipeline_stages(paper)]


def test_the_simulator_branches_are_continued_by_the_rollout_policy_or_the_base():
    from vlar_torchrl.trainers.look_ahead import rollout_policy_options, simulator_options

    distilled = rollout_policy_options("runs/x/rollout-policy")
    assert simulator_options("rollout-policy", distilled) == distilled
    # the base itself, on the frames the simulator renders for each branch step
    assert simulator_options("base", distilled) == {"imagine_frames": True}
    # a base that reads the state continues them already: nothing to render
    assert simulator_options("base", {}) == {} == simulator_options("rollout-policy", {})
    with pytest.raises(ValueError, match="unknown simulator continuation 'expert'"):
        simulator_options("expert", distilled)
    with pytest.raises(ValueError, match="simulator_continuation='nope': choose one of"):
        PipelineConfig(simulator_continuation="nope")


def test_a_world_model_worse_than_copying_is_named_in_a_warning():
    from vlar_torchrl.trainers.pipeline_stages import worse_than_copying

    def info(**errors):
        return {
            "val_by_data": {
                f"runs/r/{name}": {"val_mse_5": mse, "val_mse_5_copy_last": copy}
                for name, (mse, copy) in errors.items()
            }
        }

    assert worse_than_copying(info(demos=(1e-5, 1e-3), rollouts=(2e-4, 3e-4)), "s") is None
    assert worse_than_copying({}, "s") is None  # nothing measured per dataset
    line = worse_than_copying(
        info(demos=(1e-5, 1e-3), rollouts=(0.0218, 0.00103), search=(5e-3, 3e-3)),
        "retrain-world-model",
    )
    assert line.startswith("[retrain-world-model]")
    assert "rollouts (0.0218 against 0.00103)" in line and "search (0.005 against 0.003)" in line
    assert "demos" not in line  # better than copying there
