"""The benchmark interface: the protocol, the registry, the point-mass benchmark end to end,
and the headless-rendering set-up living in the environments."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig
from vlar_torchrl.envs.point_mass import PointMassConfig, PointMassEnv, PointMassExpert

from vlar_torchrl import benchmarks
from vlar_torchrl.benchmarks import (
    Benchmark,
    env_config_for,
    get_benchmark,
    missing_members,
    register_benchmark,
)
from vlar_torchrl.evaluation import EvalConfig, evaluate, read_episodes

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}


@pytest.fixture
def registry(monkeypatch):
    """The registry, restored after the test."""
    monkeypatch.setattr(benchmarks, "_REGISTRY", dict(benchmarks._REGISTRY))
    monkeypatch.setattr(benchmarks, "_LOADED", dict(benchmarks._LOADED))


def _seeded(seed: int) -> TensorDict:
    return TensorDict({"episode_seed": torch.tensor([seed])}, batch_size=[])


# ---------------------------------------------------------------- protocol and registry
@pytest.mark.parametrize("name", ["metaworld", "point-mass"])
def test_builtin_benchmarks_implement_the_protocol(name):
    bench = get_benchmark(name)
    assert isinstance(bench, Benchmark) and not missing_members(bench)
    assert bench.name == name and get_benchmark(name) is bench  # loaded once
    tasks = bench.resolve_tasks(bench.default_suite)
    assert set(tasks) <= set(bench.tasks())
    assert all(isinstance(bench.instruction_for(t), str) for t in tasks)
    for group, members in bench.difficulty_groups().items():
        assert group in bench.suites() and set(members) <= set(bench.tasks())
    assert bench.expert(tasks[0]) is not None
    assert dataclasses.is_dataclass(bench.config_type) and hasattr(bench.config_type, "validate")
    assert len(bench.action_names) >= 1 and bench.state_dim >= 1 and bench.fps > 0


def test_metaworld_is_the_default_and_keeps_its_suites():
    bench = get_benchmark()
    assert bench.name == "metaworld" and bench.config_type is MetaWorldConfig
    assert list(bench.difficulty_groups()) == ["easy", "medium", "hard", "very_hard"]
    assert bench.resolve_tasks("reach") == ["reach-v3"]
    with pytest.raises(ValueError, match="unknown task or suite 'nosuch'"):
        bench.resolve_tasks("nosuch")


def test_unknown_benchmark_lists_the_known_ones():
    with pytest.raises(ValueError, match="unknown benchmark 'nosuch': choose one of metaworld"):
        get_benchmark("nosuch")
    with pytest.raises(ValueError, match="unknown benchmark"):
        EvalConfig(benchmark="nosuch").validate()
    with pytest.raises(ValueError, match="cannot import module"):
        get_benchmark("no_such_module:BENCH")


def test_register_by_object_import_path_and_entry_point(registry, monkeypatch):
    from vlar_torchrl.envs.point_mass import PointMassBenchmark

    class Other(PointMassBenchmark):
        name = "other"

    register_benchmark("other", Other)  # a class: instantiated
    assert isinstance(get_benchmark("other"), Other) and "other" in benchmarks.benchmark_names()
    with pytest.raises(ValueError, match="already registered"):
        register_benchmark("other", Other())
    with pytest.raises(ValueError, match="is named 'other', not 'x'"):
        register_benchmark("x", Other())
    with pytest.raises(TypeError, match="lacks .*make_env"):
        register_benchmark("bad", object())
    # an import path, loaded when first used
    register_benchmark("pm", "vlar_torchrl.envs.point_mass:PointMassBenchmark")
    with pytest.raises(ValueError, match="loads one named 'point-mass'"):
        get_benchmark("pm")
    assert get_benchmark("vlar_torchrl.envs.point_mass:PointMassBenchmark").name == "point-mass"

    # an installed package's entry point
    from importlib.metadata import EntryPoint

    point = EntryPoint("ep-bench", f"{__name__}:_entry_point_bench", benchmarks.ENTRY_POINT_GROUP)
    monkeypatch.setattr(benchmarks, "_entry_points", lambda: {"ep-bench": point})
    assert (
        get_benchmark("ep-bench").name == "ep-bench" and "ep-bench" in benchmarks.benchmark_names()
    )


def _entry_point_bench():
    from vlar_torchrl.envs.point_mass import PointMassBenchmark

    bench = PointMassBenchmark()
    bench.name = "ep-bench"
    return bench


def test_env_config_conversion():
    pm = get_benchmark("point-mass")
    assert env_config_for(pm, MetaWorldConfig()) == PointMassConfig()
    assert env_config_for(pm, MetaWorldConfig(max_steps=30)) == PointMassConfig(max_steps=30)
    assert env_config_for(pm, {"max_steps": 7}) == PointMassConfig(max_steps=7)
    with pytest.raises(ValueError, match="has no env option camera"):
        env_config_for(pm, MetaWorldConfig(camera="topview"))
    cfg = EvalConfig(benchmark="point-mass", env=MetaWorldConfig(max_steps=20))
    assert cfg.env == PointMassConfig(max_steps=20) and cfg.suite == "pm-dev"
    assert cfg.to_json()["benchmark"] == "point-mass"
    # Meta-World configs are written as before benchmarks, so older runs resume
    assert "benchmark" not in EvalConfig().to_json()
    assert EvalConfig().suite == "mw-dev" and isinstance(EvalConfig().env, MetaWorldConfig)


# ---------------------------------------------------------------- the point-mass env
@pytest.mark.parametrize("task", ["point-reach", "point-reach-wind"])
def test_point_mass_restore_replays_bit_for_bit(task):
    env = PointMassEnv(task, return_sim_state=True)
    torch.manual_seed(0)
    actions = torch.rand(12, 2) * 2 - 1
    td = env.reset(_seeded(5))
    states = [td["sim_state"].clone()]
    observed = []
    for a in actions:
        td = env.step(td.set("action", a))["next"]
        states.append(td["sim_state"].clone())
        observed.append(td["observation", "state"].clone())
    other = PointMassEnv(task, return_sim_state=True, render=False)  # another instance
    other.reset(_seeded(99))
    start = other.reset(TensorDict({"sim_state": states[4]}, batch_size=[]))
    assert torch.equal(start["sim_state"], states[4]) and int(start["episode_seed"]) == 5
    for i, a in enumerate(actions[4:], start=4):
        start = other.step(start.set("action", a))["next"]
        assert torch.equal(start["observation", "state"], observed[i])
        assert torch.equal(start["sim_state"], states[i + 1])
    other.restore_state(states[0])  # restore_state: the same without an observation
    assert torch.equal(other.reset(TensorDict({"sim_state": states[0]}))["sim_state"], states[0])
    key = PointMassEnv.layout_key
    assert key(states[0]) == key(states[-1]) != key(env.reset(_seeded(6))["sim_state"])
    with pytest.raises(ValueError, match="same task"):
        other_task = "point-reach" if task != "point-reach" else "point-reach-wind"
        PointMassEnv(other_task, return_sim_state=True).restore_state(states[0])
    with pytest.raises(ValueError, match="11 finite values"):
        env.restore_state(torch.zeros(3))


def test_point_mass_layouts_specs_and_batched_seeds():
    env = PointMassEnv("point-reach-wind")
    a, b = env.reset(_seeded(3)), PointMassEnv("point-reach-wind").reset(_seeded(3))
    assert torch.equal(a["observation", "state"], b["observation", "state"])
    assert torch.equal(a["observation", "image"], b["observation", "image"])
    assert not torch.equal(a["observation", "state"], env.reset(_seeded(4))["observation", "state"])
    assert "episode_seed" in env.state_spec.keys()
    assert "sim_state" in PointMassEnv("point-reach", return_sim_state=True).state_spec.keys()
    from torchrl.envs.utils import check_env_specs

    check_env_specs(PointMassEnv("point-reach", return_sim_state=True))
    bench = get_benchmark("point-mass")
    batched = bench.make_batched_env("point-reach", 2, PointMassConfig(render=False))
    seeds = torch.tensor([[7], [8]])
    td = batched.reset(TensorDict({"episode_seed": seeds}, batch_size=[2]))
    assert td["episode_seed"].tolist() == [[7], [8]]
    single = PointMassEnv("point-reach", render=False).reset(_seeded(8))
    assert torch.equal(td["observation", "state"][1], single["observation", "state"])
    batched.close()
    with pytest.raises(ValueError, match="max_steps"):
        PointMassEnv("point-reach", max_steps=0)
    with pytest.raises(ValueError, match="unknown point-mass task"):
        PointMassEnv("reach")


def test_point_mass_expert_and_its_seeded_noise():
    env = PointMassEnv("point-reach-wind", render=False, max_steps=50)
    for seed in range(20):
        rollout = env.rollout(
            50,
            PointMassExpert("point-reach-wind"),
            tensordict=env.reset(_seeded(seed)),
            auto_reset=False,
        )
        assert bool(rollout["next", "success"].any())
    noisy = PointMassExpert("point-reach", noise_std=0.3, seed=1)
    near = torch.tensor([0.0, 0.0, 0.05, 0.0, 0.0, 0.0])  # half a step from the goal
    td = TensorDict(
        {
            ("observation", "state"): near,
            "episode_seed": torch.tensor([2]),
            "step_count": torch.tensor([0]),
        },
        batch_size=[],
    )
    assert PointMassExpert("point-reach")(td.clone())["action"].tolist() == [0.5, 0.0]
    first = noisy(td.clone())["action"]
    assert torch.equal(first, noisy(td.clone())["action"])  # seeded by (seed, episode, step)
    assert not torch.equal(first, PointMassExpert("point-reach")(td.clone())["action"])


# ---------------------------------------------------------------- end to end
def _vlar(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "vlar_torchrl.cli", *args],
        cwd=cwd,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_vlar_eval_point_mass_expert_end_to_end(tmp_path):
    out = tmp_path / "pm"
    args = ["eval", "--benchmark", "point-mass", "--policy", "expert", "--episodes", "3"]
    args += ["--num-envs", "2", "--env.max-steps", "40", "--out", str(out)]
    done = _vlar(*args, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "point-reach-wind" in done.stdout and "overall" in done.stdout
    config = json.loads((out / "config.json").read_text())
    assert config["benchmark"] == "point-mass" and config["suite"] == "pm-dev"
    assert config["env"]["max_steps"] == 40 and "camera" not in config["env"]
    results = json.loads((out / "results.json").read_text())
    assert results["overall"]["episodes"] == 6 and results["overall"]["success_rate"] == 1.0
    episodes = read_episodes(out / "eval.mcap")
    assert sorted(e["episode"] for e in episodes) == sorted(
        f"{t}/{i}" for t in ("point-reach", "point-reach-wind") for i in range(3)
    )
    assert {e["episode_seed"] for e in episodes} == {0, 1, 2}
    assert all(e["success"] and e["length"] <= 40 for e in episodes)
    # the same command resumes (nothing to run), more episodes extend it
    again = _vlar(*args[:-2], "--out", str(out), cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert len(read_episodes(out / "eval.mcap")) == 6
    # another benchmark's option is refused, naming it
    bad = _vlar(*args[:-2], "--env.camera", "topview", "--out", str(tmp_path / "x"), cwd=tmp_path)
    assert bad.returncode == 2
    bad = _vlar("eval", "--benchmark", "nosuch", "--out", str(tmp_path / "y"), cwd=tmp_path)
    assert bad.returncode == 2 and "unknown benchmark 'nosuch'" in bad.stderr


def test_point_mass_runs_the_same_on_the_process_backend_and_reports(tmp_path):
    from vlar_torchrl.evaluation.report import ReportConfig, write_report

    def run(name, **kw):
        cfg = EvalConfig(
            benchmark="point-mass",
            policy="expert",
            episodes=2,
            num_envs=2,
            out=tmp_path / name,
            env=PointMassConfig(render=False, max_steps=30),
            **kw,
        )
        evaluate(cfg, progress=False)
        key = lambda e: e["episode"]  # noqa: E731
        return sorted(read_episodes(tmp_path / name / "eval.mcap"), key=key)

    serial = run("serial")
    process = run("process", backend="process", workers=2)
    fields = ("episode", "episode_seed", "success", "length", "return")
    assert [[e[f] for f in fields] for e in serial] == [[e[f] for f in fields] for e in process]
    written = write_report(
        ReportConfig(runs=[tmp_path / "serial", tmp_path / "process"], out=tmp_path / "report")
    )
    markdown = Path(written["report"]).read_text()
    assert "easy (1 task)" in markdown and "hard (1 task)" in markdown  # its difficulty groups


def test_collect_point_mass_demonstrations(tmp_path):
    from vlar_torchrl.trainers.collect import CollectConfig, collect

    out = tmp_path / "demos"
    cfg = CollectConfig(
        benchmark="point-mass",
        episodes_per_task=2,
        num_envs=2,
        out=out,
        env=PointMassConfig(image_size=16, max_steps=40, steps_after_success=2),
    )
    info = collect(cfg, progress=False)
    assert info["episodes"] == 4
    meta = json.loads((out / "meta" / "info.json").read_text())
    assert meta["fps"] == 20
    assert meta["features"]["observation.state"]["shape"] == [6]
    assert meta["features"]["action"]["names"] == ["dx", "dy"]
    assert meta["features"]["observation.image"]["shape"] == [16, 16, 3]
    from vlar_torchrl.data import read_columns

    cols = read_columns(out, ["next.success"])
    assert cols["episode_index"].unique().numel() == 4
    saved = json.loads(next((out / "vlar").glob("collect-*.json")).read_text())
    assert saved["config"]["benchmark"] == "point-mass"


# ---------------------------------------------------------------- headless rendering
def test_the_method_does_not_touch_gl_and_the_envs_set_it_up(tmp_path):
    code = (
        "import os, sys;"
        "import vlar_torchrl, vlar_torchrl.search, vlar_torchrl.reasoner, vlar_torchrl.benchmarks;"
        "print('MUJOCO_GL' in os.environ, 'vlar_torchrl.envs' in sys.modules);"
        "import vlar_torchrl.envs;"
        "print(os.environ['MUJOCO_GL'])"
    )
    env = {k: v for k, v in ENV.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False", "egl"]
    # the user's choice is kept
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        env={**env, "MUJOCO_GL": "disable"},
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "False", "disable"]
