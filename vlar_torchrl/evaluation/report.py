"""A Markdown report, with tables and plots, of one or several ``vlar eval`` runs.

``vlar report RUN_DIR... --out report`` reads each run folder's ``config.json``,
``results.json`` and ``eval.mcap`` and writes into ``out``:

* ``report.md`` - the runs (policy, policy arguments, seed, episodes), success per task,
  per Meta-World difficulty suite and overall for every run (``xx.x% [lo, hi] (s/n)``, the
  95% Wilson interval and successes over episodes), the paired outcomes of every run
  against the baseline run (episodes of the same task and layout seed that it fixed or
  broke, and the exact sign test), and the figures below;
* ``success_by_task.png`` - success per task of every run, with 95% error bars;
* when the runs differ in exactly one setting (a field of :class:`EvalConfig`, or of its
  ``policy_args`` such as ``policy_args.position_drift``): ``sweep_<key>.png``, success
  against that setting (overall with its 95% band, one line per task), and
  ``heatmap_<key>.png``, success of every task at every value; when they differ in two
  settings, ``heatmap_<key1>__<key2>.png``, overall success over the pair;
* ``report.json`` (every number of the report) and ``report_config.json`` (the
  :class:`ReportConfig`).

A run's settings are its ``config.json`` flattened into dotted keys, its ``policy_args``
JSON merged in under ``policy_args.``; the output folder and the options that do not
change outcomes (``num_envs``, ``parallel``, ``backend``, ``workers``, ``log_images``...)
are left out, see :data:`DEFAULT_IGNORE` and ``ReportConfig.ignore``.

Examples:
    >>> a = {"policy": "drifting-expert", "policy_args": '{"position_drift": 0.0}',
    ...      "seed": 0, "num_envs": 4, "env": {"max_steps": 60}, "out": "runs/a"}
    >>> b = dict(a, policy_args='{"position_drift": 0.1}', num_envs=2, out="runs/b")
    >>> flatten_config(b)
    {'policy': 'drifting-expert', 'seed': 0, 'env.max_steps': 60, 'policy_args.position_drift': 0.1}
    >>> varying_settings([a, b])
    ['policy_args.position_drift']
    >>> format_cell({"successes": 3, "episodes": 4, "ci95": [0.3006, 0.9544]})
    '75.0% [30.1, 95.4] (3/4)'
    >>> ReportConfig(runs=[Path("runs/a"), Path("runs/b")], baseline=1).command_line()
    "vlar report runs/a runs/b --out report --baseline 1 --title 'Evaluation report'"
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path

import tyro

from .compare import sign_test_p
from .mcap_log import read_episodes
from .stats import wilson_interval

__all__ = [
    "DEFAULT_IGNORE",
    "DIFFICULTY_SUITES",
    "REPORT_CONFIG_FILE",
    "ReportConfig",
    "flatten_config",
    "format_cell",
    "varying_settings",
    "write_report",
]

#: The file that marks a folder as a report (and holds its :class:`ReportConfig`).
REPORT_CONFIG_FILE = "report_config.json"
#: Meta-World's difficulty groups (LeRobot's table, see :mod:`vlar_torchrl.envs.tasks`),
#: the per-suite rows of the success table (those the envs package defines).
DIFFICULTY_SUITES = ("easy", "medium", "hard", "very_hard")
#: Settings of ``config.json`` that never change outcomes: where the run was written, how
#: its episodes were batched and placed (backend, workers), whether frames were logged.
DEFAULT_IGNORE = (
    "out",
    "num_envs",
    "parallel",
    "backend",
    "workers",
    "ray_address",
    "log_images",
)

_UNSET = "(unset)"


class _Missing:
    """A setting that a run's config does not have (e.g. a policy argument left default)."""

    def __repr__(self) -> str:
        return _UNSET


MISSING = _Missing()


@dataclass
class ReportConfig:
    """What to report, and where.

    Attributes:
        runs: the run folders of ``vlar eval`` (each with ``results.json``).
        out: the report folder: new, empty, or a previous report (with ``--overwrite``).
        names: a label per run, in order; default: each run folder's name.
        baseline: index (in ``runs``) of the run the others are paired against.
        title: the report's title.
        overwrite: replace a previous report in ``out``.
        ignore: settings (dotted keys, or their prefixes) left out when looking for what
            differs between the runs.
    """

    runs: tyro.conf.Positional[list[Path]]
    out: Path = Path("report")
    names: list[str] | None = None
    baseline: int = 0
    title: str = "Evaluation report"
    overwrite: bool = False
    ignore: list[str] = field(default_factory=lambda: list(DEFAULT_IGNORE))

    def validate(self) -> None:
        if not self.runs:
            raise ValueError("no run folder given: pass one or more folders of `vlar eval`")
        if self.names is not None and len(self.names) != len(self.runs):
            raise ValueError(
                f"--names has {len(self.names)} label(s) for {len(self.runs)} run(s); give "
                "one label per run folder, in the same order"
            )
        if not -len(self.runs) <= self.baseline < len(self.runs):
            raise ValueError(
                f"--baseline {self.baseline} is out of range for {len(self.runs)} run(s); "
                f"use an index from 0 to {len(self.runs) - 1}"
            )
        if not self.title.strip():
            raise ValueError("--title is empty; give the report a title")

    def run_names(self) -> list[str]:
        """The label of every run: ``names``, or the folder names (with their parent
        folder when two runs share a folder name)."""
        if self.names is not None:
            names = list(self.names)
        else:
            names = [Path(r).name or str(r) for r in self.runs]
            if len(set(names)) < len(names):
                names = [f"{Path(r).parent.name}/{Path(r).name}" for r in self.runs]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(
                f"several runs are labelled {', '.join(map(repr, dup))}; give each run its "
                "own label with --names"
            )
        return names

    def command_line(self) -> str:
        """The ``vlar report`` command that gives this configuration."""
        parts = ["vlar", "report", *(str(r) for r in self.runs), "--out", str(self.out)]
        if self.names is not None:
            parts += ["--names", *self.names]
        parts += ["--baseline", str(self.baseline), "--title", self.title]
        if self.overwrite:
            parts.append("--overwrite")
        if list(self.ignore) != list(DEFAULT_IGNORE):
            parts += ["--ignore", *self.ignore]
        return " ".join(shlex.quote(p) for p in parts)

    def to_json(self) -> dict:
        data = dataclasses.asdict(self)
        data["runs"] = [str(r) for r in self.runs]
        data["out"] = str(self.out)
        return data


# ---------------------------------------------------------------------- settings
def _flatten(prefix: str, value, out: dict) -> None:
    if isinstance(value, dict) and value:
        for k, v in value.items():
            _flatten(f"{prefix}{k}.", v, out)
    else:
        out[prefix[:-1]] = value


def flatten_config(config: dict, ignore=DEFAULT_IGNORE) -> dict:
    """A run's settings as one flat dict of dotted keys.

    ``policy_args`` (a JSON object string) is parsed and merged in under ``policy_args.``;
    nested dicts become dotted keys (``env.max_steps``, ``policy_args.search.num_children``);
    keys in ``ignore`` (or below them) are dropped.
    """
    config = dict(config)
    args = config.pop("policy_args", None)
    if isinstance(args, str):
        try:
            args = json.loads(args) if args.strip() else {}
        except json.JSONDecodeError as err:
            raise ValueError(f"policy_args {args!r} is not valid JSON ({err})")
    flat: dict = {}
    for key, value in config.items():
        _flatten(f"{key}.", value, flat)
    if isinstance(args, dict):
        for key, value in args.items():
            _flatten(f"policy_args.{key}.", value, flat)
    elif args is not None:
        flat["policy_args"] = args
    ignored = tuple(ignore)
    return {
        k: v for k, v in flat.items() if not any(k == i or k.startswith(i + ".") for i in ignored)
    }


def _same(a, b) -> bool:
    if a is MISSING or b is MISSING:
        return a is b
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True) or a == b


def varying_settings(configs: list[dict], ignore=DEFAULT_IGNORE) -> list[str]:
    """The (sorted) dotted keys whose values differ across the configs, see
    :func:`flatten_config`; a key that only some configs have differs."""
    flats = [flatten_config(c, ignore) for c in configs]
    keys = sorted({k for f in flats for k in f})
    return [
        k
        for k in keys
        if any(not _same(f.get(k, MISSING), flats[0].get(k, MISSING)) for f in flats[1:])
    ]


# ------------------------------------------------------------------------ blocks
def _block(successes: int, episodes: int, errors: int | None = None) -> dict:
    lo, hi = wilson_interval(successes, episodes)
    out = {
        "successes": successes,
        "episodes": episodes,
        "success_rate": successes / episodes if episodes else None,
        "ci95": [lo, hi],
    }
    if errors is not None:
        out["errors"] = errors
    return out


def _from_results(block: dict) -> dict:
    """A task or overall block of results.json, with the numbers the report shows."""
    out = _block(int(block["successes"]), int(block["episodes"]), block.get("errors"))
    if "ci95" in block:
        out["ci95"] = [float(x) for x in block["ci95"]]
    return out


def format_cell(block: dict | None) -> str:
    """``xx.x% [lo, hi] (successes/episodes)`` of a success block, ``-`` for none."""
    if block is None:
        return "-"
    n, s = block["episodes"], block["successes"]
    lo, hi = block["ci95"]
    rate = f"{100 * s / n:.1f}%" if n else "n/a"
    text = f"{rate} [{100 * lo:.1f}, {100 * hi:.1f}] ({s}/{n})"
    if block.get("errors"):
        text += f", {block['errors']} error{'s' if block['errors'] != 1 else ''}"
    return text


def _pool(blocks: list[dict]) -> dict | None:
    if not blocks:
        return None
    errors = [b["errors"] for b in blocks if "errors" in b]
    return _block(
        sum(b["successes"] for b in blocks),
        sum(b["episodes"] for b in blocks),
        sum(errors) if errors else None,
    )


# -------------------------------------------------------------------------- runs
@dataclass
class _Run:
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
        if self.episodes_cache is None and self.mcap_note is None:
            mcap = self.path / "eval.mcap"
            if not mcap.is_file():
                self.mcap_note = f"{self.name} has no eval.mcap"
            else:
                self.episodes_cache = read_episodes(mcap)
        return self.episodes_cache


def _load_run(name: str, path: Path) -> _Run:
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(
            f"run folder {path} does not exist: pass the --out folder of a `vlar eval` run"
        )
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
    config_path = path / "config.json"
    if config_path.is_file():
        config = json.loads(config_path.read_text())
    elif "config" in results:
        config = results["config"]
    else:
        raise FileNotFoundError(
            f"{path} has no config.json (and results.json no 'config'): it was not written "
            "by `vlar eval`"
        )
    tasks = {t: _from_results(b) for t, b in results["tasks"].items()}
    overall = _from_results(results["overall"])
    errors = results["overall"].get("errors", results.get("errors"))
    return _Run(name, path, config, results, tasks, overall, errors)


def _pair(base: _Run, other: _Run) -> dict:
    """Outcomes of ``other`` against ``base`` on the episodes of both (same task, same
    episode index), per task and overall; a ``note`` when they cannot be paired."""
    base_eps, other_eps = base.episodes(), other.episodes()
    if base_eps is None or other_eps is None:
        return {"note": base.mcap_note or other.mcap_note}
    a = {(e["task"], e["episode_index"]): e for e in base_eps}
    b = {(e["task"], e["episode_index"]): e for e in other_eps}
    shared = sorted(set(a) & set(b))
    # an episode that crashed (``error``) says nothing about the policy: not paired
    common = [k for k in shared if not a[k].get("error") and not b[k].get("error")]
    if not common:
        return {"note": f"{other.name} and {base.name} have no (error-free) episode in common"}
    for key in common:
        if a[key]["episode_seed"] != b[key]["episode_seed"]:
            return {
                "note": f"episode {key[0]}/{key[1]} ran layout seed {a[key]['episode_seed']} "
                f"in {base.name} but {b[key]['episode_seed']} in {other.name}: run both "
                "with the same --seed to pair them"
            }

    def count(keys):
        fixed = sum(1 for k in keys if b[k]["success"] and not a[k]["success"])
        broken = sum(1 for k in keys if a[k]["success"] and not b[k]["success"])
        return {
            "pairs": len(keys),
            "fixed": fixed,
            "broken": broken,
            "p": sign_test_p(fixed, broken),
        }

    tasks = list(dict.fromkeys(k[0] for k in common))
    return {
        "tasks": {t: count([k for k in common if k[0] == t]) for t in tasks},
        "overall": count(common),
        "errors_left_out": len(shared) - len(common),
    }


# ---------------------------------------------------------------------- sweeps
def _label(value) -> str:
    if value is MISSING:
        return _UNSET
    return value if isinstance(value, str) else json.dumps(value)


def _value(settings: dict, key: str):
    """A run's value of a setting, None where it has none (for report.json)."""
    value = settings.get(key, MISSING)
    return None if value is MISSING else value


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _axis(values: list) -> tuple[list, bool]:
    """The distinct values of a setting in plot order, and whether they are numeric."""
    numeric = all(_is_number(v) for v in values)
    distinct: list = []
    for v in values:
        if not any(_same(v, d) for d in distinct):
            distinct.append(v)
    if numeric:
        distinct.sort()
    return distinct, numeric


def _safe(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", key)


def _sweep(runs: list[_Run], settings: list[dict], key: str, tasks: list[str]) -> dict:
    values = [s.get(key, MISSING) for s in settings]
    axis, numeric = _axis(values)
    points = []
    for v in axis:
        members = [r for r, rv in zip(runs, values) if _same(rv, v)]
        points.append(
            {
                "value": None if v is MISSING else v,
                "label": _label(v),
                "runs": [r.name for r in members],
                "overall": _pool([r.overall for r in members]),
                "tasks": {t: _pool([r.tasks[t] for r in members if t in r.tasks]) for t in tasks},
            }
        )
    return {"key": key, "numeric": numeric, "points": points}


def _pair_grid(runs: list[_Run], settings: list[dict], keys: list[str]) -> dict:
    k1, k2 = keys
    v1 = [s.get(k1, MISSING) for s in settings]
    v2 = [s.get(k2, MISSING) for s in settings]
    rows, _ = _axis(v1)
    cols, _ = _axis(v2)
    grid = []
    for a in rows:
        line = []
        for b in cols:
            members = [r for r, x, y in zip(runs, v1, v2) if _same(x, a) and _same(y, b)]
            line.append(_pool([r.overall for r in members]))
        grid.append(line)
    return {
        "keys": [k1, k2],
        "rows": [_label(v) for v in rows],
        "cols": [_label(v) for v in cols],
        "overall": grid,
    }


# ------------------------------------------------------------------------- plots
def _rate(block: dict | None) -> float:
    if block is None or not block["episodes"]:
        return math.nan
    return 100.0 * block["successes"] / block["episodes"]


def _plot_success_by_task(plt, path: Path, runs: list[_Run], tasks: list[str], title: str):
    groups = tasks + ["overall"]
    n = len(runs)
    width = 0.8 / n
    fig, ax = plt.subplots(figsize=(max(6.0, 1.5 + len(groups) * (0.35 * n + 0.5)), 4.2))
    for i, run in enumerate(runs):
        blocks = [run.tasks.get(t) for t in tasks] + [run.overall]
        xs, ys, lo, hi = [], [], [], []
        for g, b in enumerate(blocks):
            if b is None:
                continue
            r = _rate(b)
            xs.append(g - 0.4 + width * (i + 0.5))
            ys.append(r)
            lo.append(max(0.0, r - 100 * b["ci95"][0]))
            hi.append(max(0.0, 100 * b["ci95"][1] - r))
        ax.bar(xs, ys, width, yerr=[lo, hi], capsize=3, label=run.name)
    ax.set_xticks(range(len(groups)), groups, rotation=20, ha="right")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{title}: success per task (95% CI)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_sweep(plt, path: Path, sweep: dict, tasks: list[str]):
    points = sweep["points"]
    xs = [p["value"] for p in points] if sweep["numeric"] else list(range(len(points)))
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for t in tasks:
        ys = [_rate(p["tasks"][t]) for p in points]
        ax.plot(xs, ys, marker=".", linestyle="--", linewidth=1, alpha=0.7, label=t)
    overall = [_rate(p["overall"]) for p in points]
    lo = [100 * p["overall"]["ci95"][0] for p in points]
    hi = [100 * p["overall"]["ci95"][1] for p in points]
    ax.fill_between(xs, lo, hi, color="black", alpha=0.12, label="overall 95% CI")
    ax.plot(xs, overall, marker="o", color="black", linewidth=2, label="overall")
    if not sweep["numeric"]:
        ax.set_xticks(xs, [p["label"] for p in points], rotation=20, ha="right")
    ax.set_xlabel(sweep["key"])
    ax.set_ylabel("success (%)")
    ax.set_ylim(-3, 103)
    ax.set_title(f"success against {sweep['key']}")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_heatmap(plt, path: Path, grid, row_labels, col_labels, xlabel, ylabel, title):
    import numpy as np

    data = np.array([[_rate(b) for b in row] for row in grid], dtype=float)
    fig, ax = plt.subplots(
        figsize=(max(4.5, 1.6 + 1.0 * len(col_labels)), max(2.6, 1.2 + 0.5 * len(row_labels)))
    )
    image = ax.imshow(np.ma.masked_invalid(data), vmin=0, vmax=100, cmap="viridis", aspect="auto")
    for i, row in enumerate(grid):
        for j, block in enumerate(row):
            if block is None:
                ax.text(j, i, "-", ha="center", va="center", color="grey")
                continue
            r = _rate(block)
            ax.text(
                j,
                i,
                f"{r:.0f}%\n({block['successes']}/{block['episodes']})",
                ha="center",
                va="center",
                fontsize=8,
                color="black" if r > 60 else "white",
            )
    ax.set_xticks(range(len(col_labels)), col_labels, rotation=20, ha="right")
    ax.set_yticks(range(len(row_labels)), row_labels)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    fig.colorbar(image, ax=ax, label="success (%)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------ output
def _prepare_out(cfg: ReportConfig) -> None:
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} is a file; choose a folder for the report")
    if not out.exists() or not any(out.iterdir()):
        out.mkdir(parents=True, exist_ok=True)
        return
    if not (out / REPORT_CONFIG_FILE).is_file():
        raise FileExistsError(
            f"--out {out} exists, is not empty and is not a report of `vlar report` (no "
            f"{REPORT_CONFIG_FILE}); choose another --out"
        )
    if not cfg.overwrite:
        raise FileExistsError(
            f"--out {out} holds a previous report; pass --overwrite to replace it, or choose "
            "another --out"
        )
    previous = ["report.md", "report.json", REPORT_CONFIG_FILE]
    try:
        previous += json.loads((out / "report.json").read_text()).get("files", [])
    except (FileNotFoundError, json.JSONDecodeError):
        previous += [p.name for p in out.glob("*.png")]
    for name in set(previous):
        target = out / Path(name).name  # only files of the report folder itself
        if target.is_file():
            target.unlink()


def _md(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _md_table(header: list[str], rows: list[list[str]], left: int = 1) -> list[str]:
    """A Markdown table, its first ``left`` columns left-aligned, the others right."""
    lines = ["| " + " | ".join(_md(h) for h in header) + " |"]
    lines.append("|" + "|".join([":---"] * left + ["---:"] * (len(header) - left)) + "|")
    lines += ["| " + " | ".join(_md(c) for c in row) + " |" for row in rows]
    return lines


def _text_table(header: list[str], rows: list[list[str]]) -> str:
    table = [header] + rows
    widths = [max(len(r[i]) for r in table) for i in range(len(header))]
    lines = [
        "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
        for r in table
    ]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def _suite_rows(runs: list[_Run], tasks: list[str]) -> list[dict]:
    from vlar_torchrl.envs import resolve_tasks, suite_names

    rows = []
    for suite in (s for s in DIFFICULTY_SUITES if s in suite_names()):
        members = [t for t in resolve_tasks(suite) if t in tasks]
        if not members:
            continue
        rows.append(
            {
                "name": suite,
                "kind": "suite",
                "tasks": members,
                "cells": {
                    r.name: _pool([r.tasks[t] for t in members if t in r.tasks]) for r in runs
                },
            }
        )
    return rows


def write_report(cfg: ReportConfig) -> dict:
    """Write the report of ``cfg.runs`` into ``cfg.out`` (see the module's docstring).

    Returns:
        ``out``, ``report`` (the path of report.md), ``files`` (names written in ``out``),
        ``varying`` (the settings that differ), ``table`` (the success table as text) and
        ``data`` (what report.json holds).

    Raises:
        FileNotFoundError: a run folder, or its results.json, does not exist.
        FileExistsError: ``out`` is not empty and not a previous report, or is a previous
            report and ``cfg.overwrite`` is off.
        ValueError: inconsistent options (labels, baseline index).
    """
    cfg.validate()
    names = cfg.run_names()
    runs = [_load_run(n, p) for n, p in zip(names, cfg.runs)]
    baseline = runs[cfg.baseline]
    tasks = list(dict.fromkeys(t for r in runs for t in r.tasks))
    settings = [flatten_config(r.config, cfg.ignore) for r in runs]
    varying = varying_settings([r.config for r in runs], cfg.ignore)

    rows = [
        {"name": t, "kind": "task", "cells": {r.name: r.tasks.get(t) for r in runs}} for t in tasks
    ]
    rows += _suite_rows(runs, tasks)
    rows.append({"name": "overall", "kind": "overall", "cells": {r.name: r.overall for r in runs}})
    paired = {r.name: _pair(baseline, r) for r in runs if r is not baseline}
    sweep = _sweep(runs, settings, varying[0], tasks) if len(varying) == 1 else None
    grid = _pair_grid(runs, settings, varying) if len(varying) == 2 else None

    _prepare_out(cfg)
    out = Path(cfg.out)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures: dict[str, str] = {}
    figures["success_by_task"] = "success_by_task.png"
    _plot_success_by_task(plt, out / figures["success_by_task"], runs, tasks, cfg.title)
    if sweep is not None:
        key = sweep["key"]
        figures["sweep"] = f"sweep_{_safe(key)}.png"
        _plot_sweep(plt, out / figures["sweep"], sweep, tasks)
        figures["heatmap"] = f"heatmap_{_safe(key)}.png"
        _plot_heatmap(
            plt,
            out / figures["heatmap"],
            [[p["tasks"][t] for p in sweep["points"]] for t in tasks]
            + [[p["overall"] for p in sweep["points"]]],
            tasks + ["overall"],
            [p["label"] for p in sweep["points"]],
            key,
            "task",
            f"success per task against {key}",
        )
    if grid is not None:
        k1, k2 = grid["keys"]
        figures["pair_heatmap"] = f"heatmap_{_safe(k1)}__{_safe(k2)}.png"
        _plot_heatmap(
            plt,
            out / figures["pair_heatmap"],
            grid["overall"],
            grid["rows"],
            grid["cols"],
            k2,
            k1,
            "overall success",
        )

    # ---- markdown
    header = ["task"] + [r.name for r in runs]

    def row_cells(row):
        label = row["name"]
        if row["kind"] == "suite":
            label = f"{row['name']} ({len(row['tasks'])} task{'s' * (len(row['tasks']) > 1)})"
        return [label] + [format_cell(row["cells"][r.name]) for r in runs]

    table_rows = [row_cells(row) for row in rows]
    md = [f"# {cfg.title}", "", "Made with:", "", "```", cfg.command_line(), "```", ""]
    md += ["## Runs", ""]
    md += _md_table(
        ["run", "folder", "policy", "policy_args", "suite", "seed", "episodes/task", "errors"],
        [
            [
                f"{r.name}{' (baseline)' if r is baseline else ''}",
                f"`{r.path}`",
                str(r.config.get("policy", "?")),
                f"`{r.config.get('policy_args', '{}')}`",
                str(r.config.get("suite", "?")),
                str(r.config.get("seed", "?")),
                str(r.config.get("episodes", "?")),
                "-" if r.errors is None else str(r.errors),
            ]
            for r in runs
        ],
        left=5,
    )
    md += ["", "## What differs between the runs", ""]
    if len(runs) == 1:
        md.append("A single run.")
    elif not varying:
        md.append("The runs share all their settings.")
    else:
        values = {k: [_label(s.get(k, MISSING)) for s in settings] for k in varying}
        md += _md_table(["setting"] + [r.name for r in runs], [[k] + values[k] for k in varying])
        md.append("")
        if len(varying) == 1:
            md.append(f"One setting varies, `{varying[0]}`: see the sweep below.")
        elif len(varying) == 2:
            md.append(
                f"Two settings vary, `{varying[0]}` and `{varying[1]}`: see the heat-map of "
                "overall success over the pair below."
            )
        else:
            md.append(
                f"The runs differ in {len(varying)} settings "
                f"({', '.join(f'`{k}`' for k in varying)}), so there is no sweep plot."
            )
    md += ["", "## Success", ""]
    md.append(
        "Success rate, its 95% Wilson interval and (successes/episodes) per task, per "
        "Meta-World difficulty suite (episodes pooled over its tasks here) and overall; "
        "`-`: the run has no such task."
    )
    md.append("")
    md += _md_table(header, table_rows)
    md += ["", f"![Success per task]({figures['success_by_task']})", ""]
    if len(runs) > 1:
        md += [f"## Paired outcomes against {baseline.name}", ""]
        md.append(
            f"Episodes of the same task and episode index (the same layout seed) in a run and "
            f"in {baseline.name}: *fixed* failed in {baseline.name} and succeeded in the run, "
            "*broken* the reverse; p is the two-sided exact sign test of fixed against broken."
        )
        md.append("")
        ok = {n: p for n, p in paired.items() if "overall" in p}
        if ok:
            md += _md_table(
                ["run", "pairs", "fixed", "broken", "sign-test p"],
                [
                    [
                        n,
                        str(p["overall"]["pairs"]),
                        str(p["overall"]["fixed"]),
                        str(p["overall"]["broken"]),
                        f"{p['overall']['p']:.3g}",
                    ]
                    for n, p in ok.items()
                ],
            )
            left_out = {n: p["errors_left_out"] for n, p in ok.items() if p["errors_left_out"]}
            if left_out:
                md += [
                    "",
                    "Left out: episodes that crashed in either run ("
                    + ", ".join(f"{n}: {k}" for n, k in left_out.items())
                    + ").",
                ]
            md += ["", "Per task (fixed / broken, p):", ""]
            md += _md_table(
                ["task"] + list(ok),
                [
                    [t]
                    + [
                        f"+{p['tasks'][t]['fixed']} / -{p['tasks'][t]['broken']}, "
                        f"p={p['tasks'][t]['p']:.3g}"
                        if t in p["tasks"]
                        else "-"
                        for p in ok.values()
                    ]
                    for t in tasks
                ],
            )
            md.append("")
        for n, p in paired.items():
            if "note" in p:
                md += [f"- {n}: not paired: {p['note']}", ""]
    if sweep is not None:
        md += [f"## Sweep over `{sweep['key']}`", ""]
        md += _md_table(
            [sweep["key"], "runs", "overall success"],
            [
                [p["label"], ", ".join(p["runs"]), format_cell(p["overall"])]
                for p in sweep["points"]
            ],
        )
        md += [
            "",
            f"![Success against {sweep['key']}]({figures['sweep']})",
            "",
            f"![Success per task against {sweep['key']}]({figures['heatmap']})",
            "",
        ]
    if grid is not None:
        k1, k2 = grid["keys"]
        md += [f"## Overall success over `{k1}` and `{k2}`", ""]
        md += _md_table(
            [f"{k1} \\ {k2}"] + grid["cols"],
            [
                [a] + [format_cell(b) for b in line]
                for a, line in zip(grid["rows"], grid["overall"])
            ],
        )
        md += ["", f"![Overall success over {k1} and {k2}]({figures['pair_heatmap']})", ""]

    files = ["report.md", "report.json", REPORT_CONFIG_FILE, *figures.values()]
    data = {
        "title": cfg.title,
        "command": cfg.command_line(),
        "config": cfg.to_json(),
        "baseline": baseline.name,
        "runs": [
            {
                "name": r.name,
                "path": str(r.path),
                "config": r.config,
                "settings": s,
                "errors": r.errors,
                "tasks": r.tasks,
                "overall": r.overall,
            }
            for r, s in zip(runs, settings)
        ],
        "tasks": tasks,
        "rows": rows,
        "varying": {k: [_value(s, k) for s in settings] for k in varying},
        "paired": paired,
        "sweep": sweep,
        "pair_grid": grid,
        "figures": figures,
        "files": files,
    }
    (out / "report.md").write_text("\n".join(md).rstrip() + "\n")
    (out / "report.json").write_text(json.dumps(data, indent=2))
    (out / REPORT_CONFIG_FILE).write_text(json.dumps(cfg.to_json(), indent=2))
    return {
        "out": str(out),
        "report": str(out / "report.md"),
        "files": files,
        "varying": varying,
        "table": _text_table(header, table_rows),
        "data": data,
    }
