"""The main job's pipeline end to end, on a tiny configuration."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from dataclasses import replace

import pytest
import torch
from safetensors.torch import load_file, save_file
from vlar_torchrl.trainers.pipeline import PipelineConfig, run_pipeline

from vlar_torchrl.data import dataset_episodes, read_columns
from vlar_torchrl.policies.visuomotor import VisuomotorPolicy


def test_pipeline_runs_every_stage_and_skips_them_when_run_again(tmp_path, capsys):
    cfg = PipelineConfig(
        suite="reach",
        demos_per_task=2,
        eval_episodes=1,
        num_envs=1,
        policy_steps=30,
        rollouts_per_task=2,  # one held out by the rollout policy's training
        value_steps=50,
        world_model_steps=50,
        max_steps=30,
        rollout_policy_steps=30,
        rollout_policy_episodes_per_task=2,
        success_region_episodes_per_task=1,
        search_episodes_per_task=0,  # the second run below collects them
        # the horizon search, tiny: the visuomotor base reads images no world model here
        # renders, so a state policy distilled from its rollouts acts in its place
        reasoner_args=json.dumps({"horizon": {"horizon": 2, "continuation": 2, "num_children": 2}}),
        out=tmp_path / "main",
    )
    threads = torch.get_num_threads()
    report = run_pipeline(cfg, progress=False)
    assert torch.get_num_threads() == threads  # train_threads only while it runs
    out = tmp_path / "main"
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
    args = json.loads(
        json.loads((out / "eval-reasoner-learned" / "results.json").read_text())["config"][
            "policy_args"
        ]
    )
    assert args["world_model"] == str(out / "world-model") and args["base"] == "visuomotor"
    assert args["rollout_policy_args"] == {"path": str(out / "rollout-policy")}
    distilled = VisuomotorPolicy.from_pretrained(out / "rollout-policy")
    assert not distilled.config.use_image and ("observation", "image") not in distilled.in_keys
    # the rollout policy's own episodes, collected without rendering, train the world model
    imagined = read_columns(out / "rollout-policy-episodes", ["action"])
    assert imagined["episode_index"].unique().numel() == 2
    info = json.loads((out / "rollout-policy-episodes" / "meta" / "info.json").read_text())
    assert "observation.image" not in info["features"]
    # the rollout policy alone, from the folder it was trained into
    collected = json.loads(
        (out / "rollout-policy-episodes" / "vlar" / "collect-000.json").read_text()
    )
    assert collected["config"]["policy"] == "visuomotor"
    assert json.loads(collected["config"]["policy_args"]) == {"path": str(out / "rollout-policy")}
    trained_on = json.loads((out / "world-model" / "train_world_model_config.json").read_text())
    names = ("demos", "rollouts", "rollout-policy-episodes", "success-region")
    assert trained_on["data"] == [str(out / name) for name in names]
    # the expert's episodes across the success region, without rendering
    region = json.loads((out / "success-region" / "vlar" / "collect-000.json").read_text())
    assert region["config"]["policy"] == "held-correction"
    assert region["config"]["env"]["render"] is False
    assert json.loads(region["config"]["policy_args"])["policy"] == "expert"
    assert trained_on["per_task"] is True  # conditioned on the task
    # every evaluation, the expert's reference row included, ran the same layouts
    stages = ("eval-expert", "eval-base", "eval-reasoner", "eval-reasoner-learned")
    seeds = {json.loads((out / s / "results.json").read_text())["config"]["seed"] for s in stages}
    assert len(seeds) == 1
    table = (out / "comparison.txt").read_text()
    assert "simulator+value" in table and "learned wm+value" in table
    markdown = (out / "report" / "report.md").read_text()
    assert report["report"] == str(out / "report" / "report.md")
    assert "simulator+value" in markdown and (out / "report" / "success_by_task.png").is_file()
    meta = json.loads((out / "value" / "config.json").read_text())
    assert meta["metrics"]["rollouts"]["episodes"] == 2
    capsys.readouterr()
    again = run_pipeline(cfg, progress=False)
    printed = capsys.readouterr().out
    lines = printed.splitlines()
    for stage in (
        "collect",
        "train-policy",
        "collect-rollouts",
        "train-rollout-policy",
        "collect-rollout-policy-episodes",
        "collect-success-region",
        "fit-prior",
        "train-value",
        "train-world-model",
    ):
        assert any(x.startswith(f"[{stage}]") and x.endswith("exists, skipping") for x in lines)
    assert again["eval-base"] == report["eval-base"]
    # the base itself continuing the simulator's branches, on the frames it renders: the
    # simulator column's folder of the rollout policy's continuation is not resumed
    by_base = replace(cfg, simulator_continuation="base", skip=("eval-reasoner-learned",))
    with pytest.raises(FileExistsError, match="rollout_policy_args.path .* is no longer among"):
        run_pipeline(by_base, progress=False)
    shutil.move(out / "eval-reasoner", tmp_path / "eval-reasoner-rollout-policy")
    run_pipeline(by_base, progress=False)
    simulator = json.loads((out / "eval-reasoner" / "results.json").read_text())["config"]
    simulator = json.loads(simulator["policy_args"])
    assert simulator["imagine_frames"] is True and "rollout_policy" not in simulator
    assert "world_model" not in simulator  # the simulator, the reasoner's default
    assert (simulator["base"], simulator["value"]) == ("visuomotor", str(out / "value"))
    with pytest.raises(ValueError, match="simulator_continuation='nope': choose one of"):
        replace(cfg, simulator_continuation="nope")
    # a world model trained on other data is not silently reused: the run names it
    with pytest.raises(FileExistsError, match="world-model was trained on .*move"):
        run_pipeline(replace(cfg, rollout_policy_episodes_per_task=0), progress=False)
    # nor one trained task-blind (as before the option) where this run's is per task
    saved = out / "world-model" / "train_world_model_config.json"
    saved.write_text(json.dumps({k: v for k, v in trained_on.items() if k != "per_task"}))
    with pytest.raises(FileExistsError, match="trained task-blind"):
        run_pipeline(cfg, progress=False)
    saved.write_text(json.dumps(trained_on))

    # a second run on the first one's demonstrations (one dataset for several base
    # policies), without the expert's reference row, with the oracle column run first:
    # the other two reasoner columns are skipped, then added by a run without skip
    second = tmp_path / "second"
    shared = replace(
        cfg,
        demos=out / "demos",
        eval_expert=False,
        base_policy="drifting-expert",
        out=second,
        eval_oracle=True,
        skip=("eval-reasoner", "eval-reasoner-learned"),
        search_episodes_per_task=1,  # the search's own episodes train the world model too
    )
    assert shared.stages[-2:] == ("eval-base", "eval-reasoner-oracle")
    assert "collect-search-episodes" in shared.stages and "retrain-world-model" in shared.stages
    assert "retrain-world-model" not in cfg.stages
    assert cfg.stages[-1] != shared.stages[-1]
    first = run_pipeline(shared, progress=False)
    assert not (second / "eval-reasoner").exists() and "eval-reasoner-learned" not in first
    oracle_first = json.loads((second / "eval-reasoner-oracle" / "results.json").read_text())
    result = run_pipeline(replace(shared, skip=()), progress=False)
    assert (second / "eval-reasoner" / "results.json").is_file()
    assert (second / "eval-reasoner-learned" / "results.json").is_file()
    assert not (second / "demos").exists() and not (second / "eval-expert").exists()
    # the reasoner's own episode, searched with the first world model, on layouts of its own
    searched = json.loads((second / "search-episodes" / "vlar" / "collect-000.json").read_text())
    assert searched["config"]["policy"] == "reasoner" and searched["config"]["seed"] == 38000
    assert json.loads(searched["config"]["policy_args"])["world_model"] == str(
        second / "world-model-first"
    )
    assert read_columns(second / "search-episodes", ["action"])["episode_index"].numel() == 30

    # the last model trained on the first one's data and the search's episodes
    def data_of(name):
        return json.loads((second / name / "train_world_model_config.json").read_text())["data"]

    searched_data = [*data_of("world-model-first"), str(second / "search-episodes")]
    assert data_of("world-model") == searched_data
    learned = json.loads((second / "eval-reasoner-learned" / "results.json").read_text())
    learned_args = json.loads(learned["config"]["policy_args"])
    assert learned_args["world_model"] == str(second / "world-model")
    assert "eval-expert" not in result and result["eval-base"]["episodes"] == 1
    oracle = json.loads((second / "eval-reasoner-oracle" / "results.json").read_text())
    oracle_args = json.loads(oracle["config"]["policy_args"])
    assert oracle_args["value"] == "oracle" and "world_model" not in oracle_args
    assert result["eval-reasoner-oracle"] == oracle["overall"] == oracle_first["overall"]
    assert "paired eval-reasoner-oracle" in result
    assert "simulator+oracle" in (second / "report" / "report.md").read_text()
    assert str(out / "demos") in (second / "prior" / "fit_prior_config.json").read_text()
    # asked for more of the search's episodes, the run adds the next layouts to the
    # dataset, and the model trained on fewer is not silently reused
    more = replace(shared, skip=(), search_episodes_per_task=2)
    with pytest.raises(FileExistsError, match="trained on 1 episodes of .*which holds 2 now"):
        run_pipeline(more, progress=False)
    grown = read_columns(second / "search-episodes", ["episode_seed"])
    assert dataset_episodes(second / "search-episodes") == 2
    assert grown["episode_index"].unique().numel() == 2
    assert grown["episode_seed"].unique().numel() == 2  # a new layout
    # the first model trained again into its folder (other weights): the search's episodes
    # were searched with the old one, and are not topped up (or reused) with the new one's
    weights = second / "world-model-first" / "model.safetensors"
    save_file({k: v + 1 for k, v in load_file(str(weights)).items()}, str(weights))
    with pytest.raises(FileExistsError, match=r"collect-search-episodes\] .*world_model"):
        run_pipeline(more, progress=False)
    with pytest.raises(ValueError, match="search_episodes_per_task must be >= 0"):
        replace(cfg, search_episodes_per_task=-1)
    with pytest.raises(ValueError, match="train_threads must be >= 1"):
        replace(cfg, train_threads=0)
    with pytest.raises(ValueError, match="eval-base.*cannot be skipped"):
        replace(cfg, skip=("eval-base",))
    with pytest.raises(ValueError, match="eval-reasoner-oracle.*cannot be skipped"):
        replace(cfg, skip=("eval-reasoner-oracle",))  # not a column of this config
    with pytest.raises(FileNotFoundError, match="not a LeRobot dataset"):
        run_pipeline(replace(cfg, demos=tmp_path / "nothing", out=tmp_path / "x"), progress=False)


def test_the_bases_that_see_the_camera_get_a_rollout_policy():
    # neither world model renders, so under the horizon search a base that reads the
    # camera (the visuomotor BC, LeRobot's ACT) needs a distilled state policy inside it
    from vlar_torchrl.trainers.imagination import reads_frames

    assert reads_frames("visuomotor", {"path": "x"}) and reads_frames("lerobot", {"path": "x"})
    assert not reads_frames("drifting-expert", {}) and not reads_frames("expert", {})


def test_the_simulator_branches_are_continued_by_the_rollout_policy_or_the_base():
    from vlar_torchrl.trainers.imagination import rollout_policy_options, simulator_options

    distilled = rollout_policy_options("runs/x/rollout-policy")
    assert simulator_options("rollout-policy", distilled) == distilled
    # the base itself, on the frames the simulator renders for each branch step
    assert simulator_options("base", distilled) == {"imagine_frames": True}
    # a base that reads the state continues them already: nothing to render
    assert simulator_options("base", {}) == {} == simulator_options("rollout-policy", {})
    with pytest.raises(ValueError, match="unknown simulator continuation 'expert'"):
        simulator_options("expert", distilled)


def test_search_episodes_need_a_learned_world_model(tmp_path):
    from types import SimpleNamespace

    from vlar_torchrl.trainers.search_episodes import collect_search_episodes

    none = SimpleNamespace(search_episodes_per_task=0)
    assert collect_search_episodes(none, {}, tmp_path / "s", progress=False) is None
    some = SimpleNamespace(search_episodes_per_task=2)
    with pytest.raises(ValueError, match="name no world_model"):
        collect_search_episodes(some, {"prior": "p"}, tmp_path / "s", progress=False)
    assert not (tmp_path / "s").exists()


def test_search_episodes_of_other_counts_are_refused(tmp_path):
    from types import SimpleNamespace

    from vlar_torchrl.trainers.search_episodes import collect_search_episodes

    out = tmp_path / "search-episodes"
    (out / "meta").mkdir(parents=True)
    (out / "meta" / "info.json").write_text(json.dumps({"total_episodes": 3}))
    (out / "vlar").mkdir()
    tasks = [{"task": "reach-v3", "episodes": 2}, {"task": "push-v3", "episodes": 1}]
    (out / "vlar" / "collect-000.json").write_text(json.dumps({"tasks": tasks}))
    cfg = SimpleNamespace(search_episodes_per_task=2, benchmark="metaworld", suite="reach,push")
    args = {"world_model": "w"}
    with pytest.raises(FileExistsError, match="holds .*'push-v3': 1.*asks for 2"):
        collect_search_episodes(cfg, args, out, progress=False)
    one_task = SimpleNamespace(search_episodes_per_task=2, benchmark="metaworld", suite="reach")
    with pytest.raises(FileExistsError, match="move .* aside"):  # push's are not asked for
        collect_search_episodes(one_task, args, out, progress=False)
    tasks[1]["episodes"] = 2
    (out / "vlar" / "collect-000.json").write_text(json.dumps({"tasks": tasks}))
    assert collect_search_episodes(cfg, args, out, progress=False) == out  # kept as it is
    fewer = SimpleNamespace(search_episodes_per_task=1, benchmark="metaworld", suite="reach,push")
    with pytest.raises(FileExistsError, match="asks for 1"):
        collect_search_episodes(fewer, args, out, progress=False)


def test_a_world_model_worse_than_copying_is_named_in_a_warning():
    from vlar_torchrl.trainers.world_model_stages import worse_than_copying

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
    assert line.startswith("vlar: warning: [retrain-world-model]")
    assert "rollouts (0.0218 against 0.00103)" in line and "search (0.005 against 0.003)" in line
    assert "demos" not in line  # better than copying there


def test_every_pipeline_option_has_its_own_help_entry():
    # tyro reads `vlar run --help` from the Attributes section; a field without an entry
    # of its own there shows a stray comment or nothing at all
    doc = PipelineConfig.__doc__
    missing = [
        f.name
        for f in dataclasses.fields(PipelineConfig)
        if not re.search(rf"^ {{8}}{f.name}:", doc, re.M)
    ]
    assert not missing, f"PipelineConfig's Attributes lack entries for {missing}"
