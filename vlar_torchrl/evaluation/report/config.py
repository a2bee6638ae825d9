"""``vlar report``'s options: :class:`ReportConfig`, and the settings a report ignores.

Examples:
    >>> ReportConfig(runs=[Path("runs/a"), Path("runs/b")], baseline=1).command_line()
    "vlar report runs/a runs/b --out report --baseline 1 --title 'Evaluation report'"
"""

from __future__ import annotations

import dataclasses
import shlex
from dataclasses import dataclass, field
from pathlib import Path

import tyro

__all__ = ["DEFAULT_IGNORE", "REPORT_CONFIG_FILE", "ReportConfig"]

#: The file that marks a folder as a report (and holds its :class:`ReportConfig`).
REPORT_CONFIG_FILE = "report_config.json"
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
