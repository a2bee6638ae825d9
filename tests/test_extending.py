"""docs/extending.md's examples (a benchmark, a world model, a planner) run as written.

The code blocks of each section are taken from the page: a Python block whose first line
is ``# NAME.py`` is written to that file, the other Python blocks run as scripts, and the
shell blocks' ``vlar`` commands run (as ``python -m vlar_torchrl.cli``), all in one
temporary folder; then their outputs are read back. The scripts run in their own
processes, so the names they register stay out of this one's registries.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "extending.md"
FENCE = re.compile(r"^```(\w+)\n(.*?)^```", re.MULTILINE | re.DOTALL)


def section(title: str) -> str:
    text = PAGE.read_text()
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start : end if end >= 0 else len(text)]


def blocks(title: str) -> list[tuple[str, str]]:
    return [(m.group(1), m.group(2)) for m in FENCE.finditer(section(title))]


def shell_commands(script: str) -> list[list[str]]:
    """The commands of a shell block (backslash continuations joined), split into words."""
    joined = re.sub(r"\\\n\s*", " ", script)
    return [shlex.split(line) for line in joined.splitlines() if line.strip()]


def test_the_page_has_its_sections():
    text = PAGE.read_text()
    for title in ("Adding a benchmark", "Adding a world model", "Adding a planner"):
        assert f"\n## {title}\n" in text
    kinds = [kind for kind, _ in blocks("Adding a benchmark")]
    assert kinds.count("python") == 2 and "bash" in kinds
    for title in ("Adding a world model", "Adding a planner"):
        assert [kind for kind, _ in blocks(title)] == ["python", "python"], title


@pytest.mark.timeout(900)
def test_adding_a_benchmark_example_runs(tmp_path):
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]),
    }
    files, scripts, commands, toml = [], [], [], []
    for kind, code in blocks("Adding a benchmark"):
        first = code.splitlines()[0]
        if kind == "python" and re.fullmatch(r"# [\w/]+\.py", first):
            path = tmp_path / first[2:]
            path.write_text(code)
            files.append(path)
        elif kind == "python":
            scripts.append(code)
        elif kind == "bash":
            commands += shell_commands(code)
        elif kind == "toml":
            toml.append(code)
    assert [p.name for p in files] == ["line_world.py"]

    for i, code in enumerate(scripts):
        script = tmp_path / f"example_{i}.py"
        script.write_text(code)
        done = subprocess.run(
            [sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True
        )
        assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.split()[:2] == ["6", "1.0"]  # what the script prints

    for words in commands:
        assignments = {}
        while "=" in words[0] and not words[0].startswith("-"):
            key, _, value = words.pop(0).partition("=")
            assignments[key] = value
        assert words[0] == "vlar", words
        assert assignments.get("PYTHONPATH") == "."
        done = subprocess.run(
            [sys.executable, "-m", "vlar_torchrl.cli", *words[1:]],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert done.returncode == 0, (words, done.stderr[-3000:])

    # what the commands wrote
    from vlar_torchrl.evaluation import read_episodes

    config = json.loads((tmp_path / "runs/line/config.json").read_text())
    assert config["benchmark"] == "line_world:BENCHMARK" and config["env"]["max_steps"] == 30
    results = json.loads((tmp_path / "runs/line/results.json").read_text())
    assert results["overall"]["episodes"] == 6 and results["overall"]["success_rate"] == 1.0
    key = lambda e: e["episode"]  # noqa: E731
    serial = sorted(read_episodes(tmp_path / "runs/line/eval.mcap"), key=key)
    process = sorted(read_episodes(tmp_path / "runs/line-process/eval.mcap"), key=key)
    fields = ("episode", "episode_seed", "success", "length", "return")
    assert [[e[f] for f in fields] for e in serial] == [[e[f] for f in fields] for e in process]
    report = (tmp_path / "runs/line-report/report.md").read_text()
    assert "easy (1 task)" in report and "hard (1 task)" in report

    # the entry point names the module's benchmark, in the registry's group
    from vlar_torchrl.benchmarks import ENTRY_POINT_GROUP

    (entry,) = toml
    assert f'[project.entry-points."{ENTRY_POINT_GROUP}"]' in entry
    assert 'line = "line_world:BENCHMARK"' in entry


def subprocess_env(folder: Path) -> dict:
    return {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join([str(folder), os.environ.get("PYTHONPATH", "")]),
    }


def write_files(title: str, folder: Path) -> tuple[list[Path], list[str]]:
    """The section's ``# NAME.py`` blocks written into ``folder``, and its other scripts."""
    files, scripts = [], []
    for kind, code in blocks(title):
        assert kind == "python", (title, kind)
        first = code.splitlines()[0]
        if re.fullmatch(r"# [\w/]+\.py", first):
            path = folder / first[2:]
            path.write_text(code)
            files.append(path)
        else:
            scripts.append(code)
    return files, scripts


def run_script(code: str, folder: Path, name: str) -> str:
    script = folder / f"{name}.py"
    script.write_text(code)
    done = subprocess.run(
        [sys.executable, str(script)],
        cwd=folder,
        env=subprocess_env(folder),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


# what the tests check beyond the page's own asserts, in a process of their own
WORLD_MODEL_CHECKS = """
import torch
from tensordict import TensorDict

import point_model
from vlar_torchrl.components import WorldModelSpec, choices
from vlar_torchrl.envs.point_mass import PointMassEnv, PointMassExpert
from vlar_torchrl.search import Planner, check_search_stats
from vlar_torchrl.search.config import HorizonConfig
from vlar_torchrl.search.horizon import HorizonPlanner
from vlar_torchrl.values import OracleRewardValue

assert "point-model" in choices()["world_model"]
spec = WorldModelSpec.from_dict({"type": "point-model", "tolerance": 0.1})
assert type(spec) is point_model.PointModelSpec and spec.tolerance == 0.1
model = spec.build("point-reach")
assert type(model) is point_model.PointModel and model.world_model.tolerance == 0.1
try:
    WorldModelSpec.from_dict({"type": "point-model", "tolerance": "small"})
    raise AssertionError("a string tolerance was accepted")
except ValueError as err:
    assert str(err) == "option 'tolerance' must be a number, got 'small'", err
# the model predicts a step of every kind of layout (wind included) as the env makes it
for task in ("point-reach", "point-reach-wind"):
    env = PointMassEnv(task, render=False)
    for seed in range(3):
        td = env.reset(TensorDict({"episode_seed": torch.tensor([seed])}))
        for _ in range(5):
            td["action"] = torch.rand(2) * 2 - 1
            pred = model.step(td.select(("observation", "state"), "success", "action").clone())
            td = env.step(td)
            real = td["next", "observation", "state"]
            assert torch.allclose(pred["next", "observation", "state"], real, atol=1e-6)
            assert torch.equal(pred["next", "success"], td["next", "success"])
            td = td["next"]
# the horizon search runs the base policy inside it: the model predicts what it reads
planner = HorizonPlanner(model, OracleRewardValue(1.0),
                         HorizonConfig(horizon=2, continuation=2, num_children=3,
                                       num_expansions=2, max_depth=2, correction_dims=None),
                         rollout_policy=PointMassExpert("point-reach"))
assert isinstance(planner, Planner)
env = PointMassEnv("point-reach", render=False)
roots = env.reset(TensorDict({"episode_seed": torch.tensor([1])})).unsqueeze(0)
roots["reasoner", "proposal"] = torch.zeros(1, 2)
stats = planner(roots)["reasoner", "search"]
check_search_stats(stats, num_children=3, action_shape=(2,))
assert int(stats["expansions"][0]) == 2 and not bool(stats["fallback"][0])
print("checked")
"""

PLANNER_CHECKS = """
import torch
from tensordict import TensorDict

import point_model
import shooting
from vlar_torchrl.components import PlannerSpec, choices
from vlar_torchrl.envs.point_mass import PointMassEnv
from vlar_torchrl.search import Planner, check_search_stats
from vlar_torchrl.values import OracleRewardValue

assert "shooting" in choices()["planner"]
assert PlannerSpec.get_choice_class("shooting") is shooting.ShootingPlannerSpec
planner = PlannerSpec.from_dict({"type": "shooting", "n": 5, "std": 0.2}).build(
    point_model.PointModel(), OracleRewardValue(1.0), None, None
)
assert type(planner) is shooting.ShootingPlanner and isinstance(planner, Planner)
try:
    PlannerSpec.from_dict({"type": "shooting", "n": 0}).validate()
    raise AssertionError("n=0 was accepted")
except ValueError as err:
    assert "n >= 1" in str(err)
# the chosen candidate is the best by value, the base policy's own is candidate 0, and a
# root draws the same candidates whatever batch it is in
env = PointMassEnv("point-reach", render=False)
roots = torch.stack([
    env.reset(TensorDict({"episode_seed": torch.tensor([s])})) for s in range(3)
])
roots["reasoner", "proposal"] = torch.zeros(3, 2)
roots["reasoner", "rng_key"] = torch.tensor([5, 6, 7])
action, stats = planner.search(roots)
check_search_stats(stats, num_children=5, action_shape=(2,))
assert torch.equal(stats["child_action"][:, 0], torch.zeros(3, 2))
assert torch.equal(stats["chosen"], stats["child_value"].argmax(-1))
assert torch.equal(action, stats["child_action"][torch.arange(3), stats["chosen"]])
alone, _ = planner.search(roots[1:2])
assert torch.equal(alone, action[1:2])
empty = planner.empty_stats(3)
assert {k: v.shape for k, v in empty.items()} == {k: v.shape for k, v in stats.items()}
print("checked")
"""


@pytest.mark.timeout(900)
def test_adding_a_world_model_example_runs(tmp_path):
    files, scripts = write_files("Adding a world model", tmp_path)
    assert [p.name for p in files] == ["point_model.py"]
    assert len(scripts) == 1
    out = run_script(scripts[0], tmp_path, "example").splitlines()
    searches, success = out[0].split()
    assert int(searches) > 0 and success == "True"
    assert out[1] == (
        "unknown option 'tolerence' of world model 'point-model': the valid ones are type, "
        "tolerance"
    )
    assert run_script(WORLD_MODEL_CHECKS, tmp_path, "checks").split() == ["checked"]


@pytest.mark.timeout(900)
def test_adding_a_planner_example_runs(tmp_path):
    write_files("Adding a world model", tmp_path)  # the planner searches in its model
    files, scripts = write_files("Adding a planner", tmp_path)
    assert [p.name for p in files] == ["shooting.py"]
    assert len(scripts) == 1
    out = run_script(scripts[0], tmp_path, "example").splitlines()
    steps, success = out[0].split()
    assert int(steps) > 0 and success == "True"
    assert (
        out[1] == "unknown option 'samples' of planner 'shooting': the valid ones are type, n, std"
    )
    assert run_script(PLANNER_CHECKS, tmp_path, "checks").split() == ["checked"]
