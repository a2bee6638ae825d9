"""What a report shows, computed from the run folders before anything is written.

:func:`analyse` loads every run (:func:`load_run`: its ``config.json``, ``results.json``
and, for pairing, ``eval.mcap``) and works out the rows of the success table (tasks,
the difficulty groups of the runs' benchmarks, overall), the paired outcomes against the
baseline (by :func:`~vlar_torchrl.evaluation.pairing.pair_episodes`), and the sweep over
one varying setting or the grid over two.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..mcap_log import read_episodes
from ..pairing import PairingError, pair_episodes
from .blocks import from_results, pool
from .config import ReportConfig
from .settings import MISSING, axis, flatten_config, label, same, varying_settings

__all__ = [
    "DIFFICULTY_SUITES",
    "Analysis",
    "Run",
    "analyse",
    "load_run",
    "pair_grid",
    "pair_runs",
    "suite_rows",
    "sweep",
]

#: Meta-World's difficulty groups (LeRobot's table, see :mod:`vlar_torchrl.envs.tasks`);
#: the success table's per-suite rows are the ``difficulty_groups()`` of each run's
#: benchmark (these, for Meta-World runs).
DIFFICULTY_SUITES = ("easy", "medium", "hard", "very_hard")


@dataclass
class Run:
    """One evaluation run folder, as the report reads it."""

    name: str
    path: Path
    config: dict
    results: dict
    tasks: dict
    overall: dict
    errors: int | None
    episodes_cache: list | None = None
    mcap_note: str | None = None

    def episodes(self) -> list[dict] | None:
        """The episode summaries of ``eval.mcap``; None (and ``mcap_note``) without it."""
        if self.episodes_cache is None and self.mcap_note is None:
            mcap = self.path / "eval.mcap"
            if not mcap.is_file():
                self.mcap_note = f"{self.name} has no eval.mcap"
            else:
                self.episodes_cache = read_episodes(mcap)
        return self.episodes_cache


def _read_results(path: Path) -> dict:
    results_path = path / "results.json"
    if not results_path.is_file():
        raise FileNotFoundError(
            f"{path} has no results.json: it is not a finished evaluation run; finish "
            f"`vlar eval` first (the same command with --out {path} resumes it)"
        )
    try:
        results = json.loads(results_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{results_path} is not valid JSON ({err}); rerun `vlar eval`")
    for key in ("tasks", "overall"):
        if key not in results:
            raise KeyError(
                f"{results_path} has no {key!r}: it was not written by `vlar eval`; rerun it"
            )
    return results


def _read_config(path: Path, results: dict) -> dict:
    config_path = path / "config.json"
    if config_path.is_file():
        return json.loads(config_path.read_text())
    if "config" in results:
        return results["config"]
    raise FileNotFoundError(
        f"{path} has no config.json (and results.json no 'config'): it was not written "
        "by `vlar eval`"
    )


def load_run(name: str, path: Path) -> Run:
    """The run folder ``path`` of ``vlar eval``, labelled ``name``."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(
            f"run folder {path} does not exist: pass the --out folder of a `vlar eval` run"
        )
    results = _read_results(path)
    config = _read_config(path, results)
    tasks = {t: from_results(b) for t, b in results["tasks"].items()}
    overall = from_results(results["overall"])
    errors = results["overall"].get("errors", results.get("errors"))
    return Run(name, path, config, results, tasks, overall, errors)


def pair_runs(base: Run, other: Run) -> dict:
    """Outcomes of ``other`` against ``base`` (see :mod:`vlar_torchrl.evaluation.pairing`),
    per task and overall; a ``note`` instead when they cannot be paired."""
    base_eps, other_eps = base.episodes(), other.episodes()
    if base_eps is None or other_eps is None:
        return {"note": base.mcap_note or other.mcap_note}
    try:
        paired = pair_episodes(base_eps, other_eps, base.name, other.name)
    except PairingError as err:
        return {"note": str(err)}
    if not paired["overall"]["pairs"]:
        return {"note": f"{other.name} and {base.name} have no (error-free) episode in common"}
    return paired


def sweep(runs: list[Run], settings: list[dict], key: str, tasks: list[str]) -> dict:
    """Success (overall and per task) at every value of the setting ``key``."""
    values = [s.get(key, MISSING) for s in settings]
    points_axis, numeric = axis(values)
    points = []
    for v in points_axis:
        members = [r for r, rv in zip(runs, values) if same(rv, v)]
        points.append(
            {
                "value": None if v is MISSING else v,
                "label": label(v),
                "runs": [r.name for r in members],
                "overall": pool([r.overall for r in members]),
                "tasks": {t: pool([r.tasks[t] for r in members if t in r.tasks]) for t in tasks},
            }
        )
    return {"key": key, "numeric": numeric, "points": points}


def pair_grid(runs: list[Run], settings: list[dict], keys: list[str]) -> dict:
    """Overall success at every pair of values of the two settings ``keys``."""
    k1, k2 = keys
    v1 = [s.get(k1, MISSING) for s in settings]
    v2 = [s.get(k2, MISSING) for s in settings]
    rows, _ = axis(v1)
    cols, _ = axis(v2)
    grid = []
    for a in rows:
        line = []
        for b in cols:
            members = [r for r, x, y in zip(runs, v1, v2) if same(x, a) and same(y, b)]
            line.append(pool([r.overall for r in members]))
        grid.append(line)
    return {
        "keys": [k1, k2],
        "rows": [label(v) for v in rows],
        "cols": [label(v) for v in cols],
        "overall": grid,
    }


def _difficulty_groups(runs: list[Run]) -> dict[str, list[str]]:
    """The difficulty groups of the runs' benchmarks (``config.json``'s ``benchmark``,
    Meta-World when it names none), merged in order; a benchmark not registered in this
    process has none here."""
    from vlar_torchrl.benchmarks import DEFAULT_BENCHMARK, get_benchmark

    groups: dict[str, list[str]] = {}
    names = []
    for r in runs:
        name = r.config.get("benchmark", DEFAULT_BENCHMARK)
        if name not in names:
            names.append(name)
    for name in names:
        try:
            bench = get_benchmark(name)
        except (ValueError, TypeError):
            continue
        for group, members in bench.difficulty_groups().items():
            have = groups.setdefault(group, [])
            have += [t for t in members if t not in have]
    return groups


def suite_rows(runs: list[Run], tasks: list[str]) -> list[dict]:
    """A row per difficulty group of the runs' benchmarks (Meta-World's ``easy`` to
    ``very_hard``) with tasks in the report, episodes pooled."""
    rows = []
    for suite, group in _difficulty_groups(runs).items():
        members = [t for t in group if t in tasks]
        if not members:
            continue
        rows.append(
            {
                "name": suite,
                "kind": "suite",
                "tasks": members,
                "cells": {
                    r.name: pool([r.tasks[t] for t in members if t in r.tasks]) for r in runs
                },
            }
        )
    return rows


def _success_rows(runs: list[Run], tasks: list[str]) -> list[dict]:
    rows = [
        {"name": t, "kind": "task", "cells": {r.name: r.tasks.get(t) for r in runs}} for t in tasks
    ]
    rows += suite_rows(runs, tasks)
    rows.append({"name": "overall", "kind": "overall", "cells": {r.name: r.overall for r in runs}})
    return rows


@dataclass
class Analysis:
    """Everything a report shows.

    Attributes:
        runs: the runs, in order; ``baseline`` the one the others are paired against.
        tasks: every task of any run, in order of appearance.
        settings: each run's :func:`~.settings.flatten_config`.
        varying: the settings that differ between the runs.
        rows: the success table: ``name``, ``kind`` (task, suite, overall), ``cells``
            (run name -> block or None) and, for a suite, its ``tasks``.
        paired: run name -> :func:`pair_runs` against the baseline (all but the baseline).
        sweep: :func:`sweep` when exactly one setting varies, else None.
        grid: :func:`pair_grid` when exactly two settings vary, else None.
    """

    runs: list[Run]
    baseline: Run
    tasks: list[str]
    settings: list[dict]
    varying: list[str]
    rows: list[dict]
    paired: dict
    sweep: dict | None
    grid: dict | None


def analyse(cfg: ReportConfig) -> Analysis:
    """Load the runs of ``cfg`` and compute what the report shows (writes nothing)."""
    runs = [load_run(n, p) for n, p in zip(cfg.run_names(), cfg.runs)]
    baseline = runs[cfg.baseline]
    tasks = list(dict.fromkeys(t for r in runs for t in r.tasks))
    settings = [flatten_config(r.config, cfg.ignore) for r in runs]
    varying = varying_settings([r.config for r in runs], cfg.ignore)
    return Analysis(
        runs=runs,
        baseline=baseline,
        tasks=tasks,
        settings=settings,
        varying=varying,
        rows=_success_rows(runs, tasks),
        paired={r.name: pair_runs(baseline, r) for r in runs if r is not baseline},
        sweep=sweep(runs, settings, varying[0], tasks) if len(varying) == 1 else None,
        grid=pair_grid(runs, settings, varying) if len(varying) == 2 else None,
    )
