"""The main job's evaluation stages: its columns on the same layouts, paired, and a report.

The pipeline (:mod:`vlar_torchrl.trainers.pipeline`) evaluates the scripted expert (the
reference row), the base policy and the reasoner around it in each of its settings, all
on the layouts of seeds ``seed + EVAL_SEED_OFFSET`` on, so that every column pairs with
the base's by layout: ``comparison.txt`` holds the table and the paired outcomes (fixed,
broken, sign test), ``report/`` the report of :mod:`vlar_torchrl.evaluation.report`.

Example:
    >>> from vlar_torchrl.trainers.pipeline_evaluations import COLUMN_NAMES, EVAL_SEED_OFFSET
    >>> EVAL_SEED_OFFSET, COLUMN_NAMES["eval-reasoner-learned"]
    (20000, 'learned wm+value')
"""

from __future__ import annotations

import json
from pathlib import Path

from vlar_torchrl.evaluation import EvalConfig, evaluate, format_table
from vlar_torchrl.evaluation.compare import comparison_table, paired_outcomes
from vlar_torchrl.evaluation.report import ReportConfig, write_report
from vlar_torchrl.pretrained import check_weight_files

from .stage_inputs import check_stage_inputs, parts_of

__all__ = ["COLUMN_NAMES", "EVAL_SEED_OFFSET", "evaluate_columns", "evaluate_expert"]

#: evaluation layouts are seeds ``seed + EVAL_SEED_OFFSET`` on: unseen in the
#: demonstrations (seeds ``seed`` on) and the rollouts (``seed + 30000`` on), and the same
#: for every evaluation, so that they pair by layout
EVAL_SEED_OFFSET = 20_000

#: each evaluation stage's name in the comparison table and the report
COLUMN_NAMES = {
    "eval-base": "base",
    "eval-reasoner": "simulator+value",
    "eval-reasoner-learned": "learned wm+value",
    "eval-reasoner-oracle": "simulator+oracle",
}


def evaluate_expert(cfg, out: Path, progress: bool) -> dict:
    """The scripted expert's reference row (``out/eval-expert``); ``cfg`` is the run's
    :class:`~vlar_torchrl.trainers.pipeline.PipelineConfig`."""
    result = evaluate(
        EvalConfig(
            policy="expert",
            suite=cfg.suite,
            episodes=cfg.eval_episodes,
            seed=cfg.seed + EVAL_SEED_OFFSET,  # the layouts of the other evaluations
            num_envs=cfg.num_envs,
            backend=cfg.backend,
            workers=cfg.workers,
            out=out / "eval-expert",
            benchmark=cfg.benchmark,
            env=cfg.env_config(),
        ),
        progress=progress,
    )
    print("[eval-expert]\n" + format_table(result))
    return result["overall"]


def evaluate_columns(cfg, out: Path, columns: dict, progress: bool) -> dict:
    """Run (or resume) each column ``stage -> (policy, policy_args)`` not in ``cfg.skip``
    (``eval-base`` first: every other column pairs with it), each only with the trained
    parts it started with; print and write the comparison, write the report. Returns
    what the pipeline reports: each column's overall result, each pairing, the report."""
    report, runs = {}, {}
    for stage, (policy, args) in columns.items():
        if stage in cfg.skip:
            print(f"[{stage}] skipped this run (skip)")
            continue
        check_weight_files(*parts_of(args).values())  # damage is not a retrained part
        check_stage_inputs(out, stage, out / stage, args)
        runs[stage] = evaluate(
            EvalConfig(
                policy=policy,
                policy_args=json.dumps(args, sort_keys=True),
                suite=cfg.suite,
                episodes=cfg.eval_episodes,
                seed=cfg.seed + EVAL_SEED_OFFSET,
                num_envs=cfg.num_envs,
                backend=cfg.backend,
                workers=cfg.workers,
                log_images=False,
                out=out / stage,
                benchmark=cfg.benchmark,
                env=cfg.env_config(render=False),
            ),
            progress=progress,
        )
        print(f"[{stage}]\n" + format_table(runs[stage]))
        report[stage] = runs[stage]["overall"]
    names = {stage: name for stage, name in COLUMN_NAMES.items() if stage in runs}
    table = comparison_table({name: runs[stage] for stage, name in names.items()})
    for stage in list(names)[1:]:
        paired = paired_outcomes(out / "eval-base", out / stage)
        table += (
            f"\n{stage} vs base, paired by layout: {paired['fixed']} fixed, "
            f"{paired['broken']} broken of {paired['pairs']} (sign test p = {paired['p']:.3g})"
        )
        report[f"paired {stage}"] = paired
    print("[base vs reasoner]\n" + table)
    (out / "comparison.txt").write_text(table + "\n")
    written = write_report(
        ReportConfig(
            runs=[out / stage for stage in names],
            names=list(names.values()),
            out=out / "report",
            title="Main job: the base policy alone and with the reasoner",
            overwrite=True,  # a re-run refreshes the report of its (resumed) evaluations
        )
    )
    print(f"[report] {written['report']}")
    report["report"] = str(written["report"])
    return report
