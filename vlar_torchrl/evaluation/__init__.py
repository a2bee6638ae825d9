"""Evaluation: episodes through TorchRL rollouts, MCAP logs (with the reasoner's searches),
success statistics, and ``vlar inspect`` of a run."""

from __future__ import annotations

from .episodes import episode_length, run_episodes
from .inspect_run import InspectConfig, export_strip, format_inspect, inspect_mcap
from .mcap_log import EpisodeLogWriter, read_episodes
from .report import ReportConfig, write_report
from .runner import EvalConfig, evaluate, format_table, summarise
from .search_log import search_records
from .stats import wilson_interval

__all__ = [
    "EpisodeLogWriter",
    "EvalConfig",
    "InspectConfig",
    "ReportConfig",
    "episode_length",
    "evaluate",
    "export_strip",
    "format_inspect",
    "format_table",
    "inspect_mcap",
    "read_episodes",
    "run_episodes",
    "search_records",
    "summarise",
    "wilson_interval",
    "write_report",
]
