"""Evaluation: episodes through TorchRL rollouts, MCAP logs, success statistics."""

from __future__ import annotations

from .episodes import episode_length, run_episodes
from .mcap_log import EpisodeLogWriter, read_episodes
from .runner import EvalConfig, evaluate, format_table, summarise
from .stats import wilson_interval

__all__ = [
    "EpisodeLogWriter",
    "EvalConfig",
    "episode_length",
    "evaluate",
    "format_table",
    "read_episodes",
    "run_episodes",
    "summarise",
    "wilson_interval",
]
