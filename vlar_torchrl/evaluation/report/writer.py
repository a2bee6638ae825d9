"""``vlar report``'s entry point: :func:`write_report` analyses the runs, then writes the
report folder (figures, ``report.md``, ``report.json``, ``report_config.json``)."""

from __future__ import annotations

import json
from pathlib import Path

from ..tables import text_table
from .analysis import Analysis, analyse
from .config import REPORT_CONFIG_FILE, ReportConfig
from .markdown import report_markdown, success_table
from .plots import write_figures
from .settings import value_or_none

__all__ = ["write_report"]


def _prepare_out(cfg: ReportConfig) -> None:
    """Make ``cfg.out`` ready for the report: new or empty, or a previous report (with
    ``cfg.overwrite``) whose files are removed."""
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


def _report_data(
    cfg: ReportConfig, analysis: Analysis, figures: dict[str, str], files: list[str]
) -> dict:
    """What ``report.json`` holds: every number of the report."""
    settings = analysis.settings
    return {
        "title": cfg.title,
        "command": cfg.command_line(),
        "config": cfg.to_json(),
        "baseline": analysis.baseline.name,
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
            for r, s in zip(analysis.runs, settings)
        ],
        "tasks": analysis.tasks,
        "rows": analysis.rows,
        "varying": {k: [value_or_none(s, k) for s in settings] for k in analysis.varying},
        "paired": analysis.paired,
        "sweep": analysis.sweep,
        "pair_grid": analysis.grid,
        "figures": figures,
        "files": files,
    }


def write_report(cfg: ReportConfig) -> dict:
    """Write the report of ``cfg.runs`` into ``cfg.out`` (see
    :mod:`vlar_torchrl.evaluation.report`).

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
    analysis = analyse(cfg)  # every run is read before anything is written
    _prepare_out(cfg)
    out = Path(cfg.out)
    figures = write_figures(out, analysis, cfg.title)
    files = ["report.md", "report.json", REPORT_CONFIG_FILE, *figures.values()]
    data = _report_data(cfg, analysis, figures, files)
    (out / "report.md").write_text(report_markdown(cfg, analysis, figures))
    (out / "report.json").write_text(json.dumps(data, indent=2))
    (out / REPORT_CONFIG_FILE).write_text(json.dumps(cfg.to_json(), indent=2))
    return {
        "out": str(out),
        "report": str(out / "report.md"),
        "files": files,
        "varying": analysis.varying,
        "table": text_table(*success_table(analysis)),
        "data": data,
    }
