"""docs/extending.md's example of adding a benchmark runs as written.

The code blocks of its section "Adding a benchmark" are taken from the page: a Python
block whose first line is ``# NAME.py`` is written to that file, the other Python blocks
run as scripts, and the shell blocks' ``vlar`` commands run (as ``python -m
vlar_torchrl.cli``), all in one temporary folder; then their outputs are read back.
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
