"""A Markdown report, with tables and plots, of one or several ``vlar eval`` runs.

``vlar report RUN_DIR... --out report`` reads each run folder's ``config.json``,
``results.json`` and ``eval.mcap`` and writes into ``out``:

* ``report.md`` - the runs (policy, policy arguments, seed, episodes), success per task,
  per difficulty suite of the runs' benchmark (Meta-World's ``easy`` to ``very_hard``)
  and overall for every run (``xx.x% [lo, hi] (s/n)``, the 95% Wilson interval and
  successes over episodes), the paired outcomes of every run
  against the baseline run (episodes of the same task and layout seed that it fixed or
  broke, and the exact sign test; a layout that errored in either run is left out, see
  :mod:`vlar_torchrl.evaluation.pairing`), and the figures below;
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

The modules, in the order a report is made: :mod:`.config` (the options),
:mod:`.settings` (what differs between runs), :mod:`.blocks` (success cells),
:mod:`.analysis` (runs, success rows, pairing, sweeps), :mod:`.plots` (figures),
:mod:`.markdown` (``report.md``) and :mod:`.writer` (:func:`write_report`).
"""

from __future__ import annotations

from .analysis import DIFFICULTY_SUITES
from .blocks import format_cell
from .config import DEFAULT_IGNORE, REPORT_CONFIG_FILE, ReportConfig
from .settings import MISSING, flatten_config, varying_settings
from .writer import write_report

__all__ = [
    "DEFAULT_IGNORE",
    "DIFFICULTY_SUITES",
    "MISSING",
    "REPORT_CONFIG_FILE",
    "ReportConfig",
    "flatten_config",
    "format_cell",
    "varying_settings",
    "write_report",
]
