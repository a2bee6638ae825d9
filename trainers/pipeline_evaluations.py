"""The main job's evaluation stages: its columns on the same layouts, paired, and a report.

The pipeline (:mod:`vlar_torchrl.trainers.pipeline`) evaluates the scripted expert (the
reference row), the base policy and the reasoner around it in each of its settings, all
on the layouts of seeds ``seed + SEEDS["eval"]`` on, so that every column pairs with
the base's by layout: ``comparison.txt`` holds the table and the paired outcomes (fixed,
broken, sign test), ``report/`` the report of :mod:`vlar_torchrl.evaluation.report`.

Example:
    >>> from vlar_torchrl.trainers.pipeline_evaluations import COLUMN_NAMES
    >>> COLUMN_NAMES["eval-reasoner-learned"]
    'learned wm+value'
"""

from __future__ import annotations

import json
from pathlib import Path

from vlar_torchrl.evaluation import EvalConfig, evaluate, format_table
from vlar_torchrl.evaluation.compare import comparison_table, paired_outcomes
from vlar_torchrl.evaluation.report import ReportConfig, write_report

__all__ = ["COLUMN_NAMES", "compare_columns", "evaluate_column"]

#: each evaluation stage's name in the comparison table and the report
COLUMN_NAMES = {
    "eval-expert": "expert",
    "eval-base": "base",
    "eval-reasoner": "simulator+value",
    "eval-reasoner-learned": "learned wm+value",
    "eval-reasoner-oracle": "simulator+oracle",
}


def evaluate_column(
    cfg, out: Path, stage: str, policy: str, args: dict, seed: int, progress: bool
) -> dict:
    """Run (or resume with more episodes) the evaluation ``stage`` of the pipeline ``cfg``
    (its :class:`~vlar_torchrl.trainers.pipeline.PipelineConfig`): ``policy`` with
    ``args`` on the layouts from ``seed`` on, into ``out/stage``; returns its overall
    result. The expert's reference row logs images; the other columns render only what
    their policy reads."""
    expert = stage == "eval-expert"
    result = evaluate(
        EvalConfig(
            policy=policy,
            policy_args=json.dumps(args, sort_keys=True),
            suite=cfg.suite,
            episodes=cfg.eval_episodes,
            seed=seed,
            num_envs=cfg.compute.num_envs,
            backend=cfg.compute.backend,
            workers=cfg.compute.workers,
            log_images=expert,
            out=out / stage,
            benchmark=cfg.benchmark,
            env=cfg.env_config() if expert else cfg.env_config(render=False),
        ),
        progress=progress,
    )
    print(f"[{stage}]\n" + format_table(result))
    return result["overall"]


def compare_columns(out: Path, stages: list[str]) -> dict:
    """Print and write ``out/comparison.txt`` (the columns side by side, and each reasoner
    column paired with ``eval-base`` by layout) and the report of the evaluations
    ``stages`` (the expert's reference row aside); returns each pairing and the report."""
    names = {s: COLUMN_NAMES[s] for s in stages if s != "eval-expert"}
    runs = {name: json.loads((out / s / "results.json").read_text()) for s, name in names.items()}
    table = comparison_table(runs)
    report = {}
    for stage in [s for s in names if s != "eval-base"]:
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
