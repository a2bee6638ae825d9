"""``report.md``: the report's Markdown, one function per section.

:func:`report_markdown` gives the whole text: the command that made it, the runs, what
differs between them, the success table, the paired outcomes against the baseline and,
when one or two settings vary, the sweep or the grid; :func:`success_table` gives the
success table's header and rows (also printed as plain text by ``vlar report``).
"""

from __future__ import annotations

from ..tables import markdown_table
from .analysis import Analysis
from .blocks import format_cell
from .config import ReportConfig
from .settings import MISSING, label

__all__ = ["report_markdown", "success_table"]


def success_table(analysis: Analysis) -> tuple[list[str], list[list[str]]]:
    """The success table: header (``task`` and the run names) and one row per task,
    difficulty suite and overall."""
    runs = analysis.runs

    def row_cells(row):
        name = row["name"]
        if row["kind"] == "suite":
            name = f"{row['name']} ({len(row['tasks'])} task{'s' * (len(row['tasks']) > 1)})"
        return [name] + [format_cell(row["cells"][r.name]) for r in runs]

    return ["task"] + [r.name for r in runs], [row_cells(row) for row in analysis.rows]


def _header(cfg: ReportConfig) -> list[str]:
    return [f"# {cfg.title}", "", "Made with:", "", "```", cfg.command_line(), "```", ""]


def _runs_section(analysis: Analysis) -> list[str]:
    md = ["## Runs", ""]
    md += markdown_table(
        ["run", "folder", "policy", "policy_args", "suite", "seed", "episodes/task", "errors"],
        [
            [
                f"{r.name}{' (baseline)' if r is analysis.baseline else ''}",
                f"`{r.path}`",
                str(r.config.get("policy", "?")),
                f"`{r.config.get('policy_args', '{}')}`",
                str(r.config.get("suite", "?")),
                str(r.config.get("seed", "?")),
                str(r.config.get("episodes", "?")),
                "-" if r.errors is None else str(r.errors),
            ]
            for r in analysis.runs
        ],
        left=5,
    )
    return md


def _varying_section(analysis: Analysis) -> list[str]:
    runs, varying = analysis.runs, analysis.varying
    md = ["", "## What differs between the runs", ""]
    if len(runs) == 1:
        return md + ["A single run."]
    if not varying:
        return md + ["The runs share all their settings."]
    values = {k: [label(s.get(k, MISSING)) for s in analysis.settings] for k in varying}
    md += markdown_table(["setting"] + [r.name for r in runs], [[k] + values[k] for k in varying])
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
    return md


def _success_section(analysis: Analysis, figures: dict[str, str]) -> list[str]:
    md = ["", "## Success", ""]
    md.append(
        "Success rate, its 95% Wilson interval and (successes/episodes) per task, per "
        "difficulty suite (episodes pooled over its tasks here) and overall; "
        "`-`: the run has no such task."
    )
    md.append("")
    md += markdown_table(*success_table(analysis))
    md += ["", f"![Success per task]({figures['success_by_task']})", ""]
    return md


def _paired_tables(analysis: Analysis, ok: dict) -> list[str]:
    md = markdown_table(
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
    md += markdown_table(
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
            for t in analysis.tasks
        ],
    )
    md.append("")
    return md


def _paired_section(analysis: Analysis) -> list[str]:
    if len(analysis.runs) < 2:
        return []
    base = analysis.baseline.name
    md = [f"## Paired outcomes against {base}", ""]
    md.append(
        f"Episodes of the same task and episode index (the same layout seed) in a run and "
        f"in {base}: *fixed* failed in {base} and succeeded in the run, "
        "*broken* the reverse; p is the two-sided exact sign test of fixed against broken."
    )
    md.append("")
    ok = {n: p for n, p in analysis.paired.items() if "overall" in p}
    if ok:
        md += _paired_tables(analysis, ok)
    for n, p in analysis.paired.items():
        if "note" in p:
            md += [f"- {n}: not paired: {p['note']}", ""]
    return md


def _sweep_section(sweep: dict | None, figures: dict[str, str]) -> list[str]:
    if sweep is None:
        return []
    key = sweep["key"]
    md = [f"## Sweep over `{key}`", ""]
    md += markdown_table(
        [key, "runs", "overall success"],
        [[p["label"], ", ".join(p["runs"]), format_cell(p["overall"])] for p in sweep["points"]],
    )
    md += [
        "",
        f"![Success against {key}]({figures['sweep']})",
        "",
        f"![Success per task against {key}]({figures['heatmap']})",
        "",
    ]
    return md


def _grid_section(grid: dict | None, figures: dict[str, str]) -> list[str]:
    if grid is None:
        return []
    k1, k2 = grid["keys"]
    md = [f"## Overall success over `{k1}` and `{k2}`", ""]
    md += markdown_table(
        [f"{k1} \\ {k2}"] + grid["cols"],
        [[a] + [format_cell(b) for b in line] for a, line in zip(grid["rows"], grid["overall"])],
    )
    md += ["", f"![Overall success over {k1} and {k2}]({figures['pair_heatmap']})", ""]
    return md


def report_markdown(cfg: ReportConfig, analysis: Analysis, figures: dict[str, str]) -> str:
    """The text of ``report.md`` (``figures``: the file names of
    :func:`~.plots.write_figures`)."""
    md = _header(cfg)
    md += _runs_section(analysis)
    md += _varying_section(analysis)
    md += _success_section(analysis, figures)
    md += _paired_section(analysis)
    md += _sweep_section(analysis.sweep, figures)
    md += _grid_section(analysis.grid, figures)
    return "\n".join(md).rstrip() + "\n"
