"""The report's figures (matplotlib, Agg): success per task, the sweep and the heat-maps.

:func:`write_figures` draws every figure an :class:`~.analysis.Analysis` calls for into the
report folder and returns their file names by role (``success_by_task``, ``sweep``,
``heatmap``, ``pair_heatmap``).
"""

from __future__ import annotations

import re
from pathlib import Path

from .analysis import Analysis, Run
from .blocks import rate

__all__ = ["figure_name", "write_figures"]


def figure_name(key: str) -> str:
    """A setting's dotted key as a file-name part."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", key)


def _save(plt, fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_success_by_task(plt, path: Path, runs: list[Run], tasks: list[str], title: str):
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
            r = rate(b)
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
    _save(plt, fig, path)


def _plot_sweep(plt, path: Path, sweep: dict, tasks: list[str]):
    points = sweep["points"]
    xs = [p["value"] for p in points] if sweep["numeric"] else list(range(len(points)))
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for t in tasks:
        ys = [rate(p["tasks"][t]) for p in points]
        ax.plot(xs, ys, marker=".", linestyle="--", linewidth=1, alpha=0.7, label=t)
    overall = [rate(p["overall"]) for p in points]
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
    _save(plt, fig, path)


def _plot_heatmap(plt, path: Path, grid, row_labels, col_labels, xlabel, ylabel, title):
    import numpy as np

    data = np.array([[rate(b) for b in row] for row in grid], dtype=float)
    fig, ax = plt.subplots(
        figsize=(max(4.5, 1.6 + 1.0 * len(col_labels)), max(2.6, 1.2 + 0.5 * len(row_labels)))
    )
    image = ax.imshow(np.ma.masked_invalid(data), vmin=0, vmax=100, cmap="viridis", aspect="auto")
    for i, row in enumerate(grid):
        for j, block in enumerate(row):
            if block is None:
                ax.text(j, i, "-", ha="center", va="center", color="grey")
                continue
            r = rate(block)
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
    _save(plt, fig, path)


def _sweep_figures(plt, out: Path, sweep: dict, tasks: list[str]) -> dict[str, str]:
    key = sweep["key"]
    figures = {
        "sweep": f"sweep_{figure_name(key)}.png",
        "heatmap": f"heatmap_{figure_name(key)}.png",
    }
    _plot_sweep(plt, out / figures["sweep"], sweep, tasks)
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
    return figures


def _grid_figure(plt, out: Path, grid: dict) -> dict[str, str]:
    k1, k2 = grid["keys"]
    name = f"heatmap_{figure_name(k1)}__{figure_name(k2)}.png"
    _plot_heatmap(
        plt, out / name, grid["overall"], grid["rows"], grid["cols"], k2, k1, "overall success"
    )
    return {"pair_heatmap": name}


def write_figures(out: Path, analysis: Analysis, title: str) -> dict[str, str]:
    """Draw the figures of ``analysis`` into the folder ``out``; their file names by role."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures = {"success_by_task": "success_by_task.png"}
    _plot_success_by_task(
        plt, out / figures["success_by_task"], analysis.runs, analysis.tasks, title
    )
    if analysis.sweep is not None:
        figures.update(_sweep_figures(plt, out, analysis.sweep, analysis.tasks))
    if analysis.grid is not None:
        figures.update(_grid_figure(plt, out, analysis.grid))
    return figures
