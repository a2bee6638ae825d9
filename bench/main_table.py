"""The main table (the paper's Table I on our benchmark): two base policies, alone and
with the reasoner on the learned and on the simulator world model.

Built on the main job's pipeline (:mod:`vlar_torchrl.trainers.pipeline`), at the table's
size, all under ``--out``:

1. ``demos``: the pipeline's own ``collect`` stage, shared by both bases;
2. ``act``: LeRobot's ACT trained on them by LeRobot's own trainer (``--act-steps``);
3. ``bc`` and ``act-eval``: the pipeline once per base policy (the behaviour-cloned
   visuomotor policy, trained there, then ACT), on the shared demonstrations, with the
   same recipe and the same evaluation layouts (seeds ``seed + 20000`` on);
4. ``report``, ``main_table.md`` / ``main_table.json``: success per task and overall
   for every setting, paired against each base.

Every pipeline option is a flag of its own, as ``vlar run`` has it (``--eval-episodes``,
``--steps.world-model``, ``--evaluations``...); the defaults below are the table's.
Every stage is reused or refused as the pipeline's are; a rerun with more
``--eval-episodes`` extends every evaluation with the next layouts.

    python bench/main_table.py --eval-episodes 50 [--out bench_runs/main-table]
        [--bases bc act] [--evaluations eval-base eval-reasoner-oracle ...]
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Literal

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import tyro  # noqa: E402
from vlar_torchrl.trainers.lerobot_policy import TrainLeRobotConfig, train_lerobot  # noqa: E402
from vlar_torchrl.trainers.pipeline import (  # noqa: E402
    PipelineConfig,
    TrainingSteps,
    run_pipeline,
)
from vlar_torchrl.trainers.pipeline_stages import pipeline_stages  # noqa: E402
from vlar_torchrl.trainers.stage_graph import Stage, plan, record_start  # noqa: E402

from vlar_torchrl.evaluation.report import ReportConfig, write_report  # noqa: E402
from vlar_torchrl.evaluation.stats import wilson_interval  # noqa: E402


def _table_pipeline() -> PipelineConfig:
    """The pipeline at the table's size (50 demonstrations and 50 layouts per task)."""
    return PipelineConfig(
        out=Path("bench_runs/main-table"),
        demos_per_task=50,
        eval_episodes=50,
        steps=TrainingSteps(policy=5000, world_model=10_000),
        rollouts_per_task=5,
        rollout_policy_episodes_per_task=25,
        # 35 measured +5.5 points (26 fixed / 4 broken) where 15 gave +5.2 (27 / 6)
        # around BC (BENCHMARKS.md)
        search_episodes_per_task=35,
    )


@dataclass
class MainTableConfig:
    """The main table.

    Attributes:
        pipeline: the pipeline every base runs (its ``out`` is the table's folder; each
            base runs in a folder of its own inside it).
        bases: the bases to run, of ``bc`` and ``act`` (ACT is trained only when it runs).
        act_steps: LeRobot's ACT training steps.
    """

    pipeline: Annotated[PipelineConfig, tyro.conf.OmitArgPrefixes] = field(
        default_factory=_table_pipeline
    )
    bases: tuple[Literal["bc", "act"], ...] = ("bc", "act")
    act_steps: int = 3000

    def __post_init__(self):
        if not self.bases:
            raise ValueError("bases: choose at least one of bc, act")


#: (folder under --out, row label) of the table's columns, in order
SETTINGS = (
    ("bc/eval-expert", "scripted expert"),
    ("bc/eval-base", "BC"),
    ("bc/eval-reasoner-learned", "BC + reasoner (learned WM)"),
    ("bc/eval-reasoner", "BC + reasoner (simulator)"),
    ("act-eval/eval-base", "ACT"),
    ("act-eval/eval-reasoner-learned", "ACT + reasoner (learned WM)"),
    ("act-eval/eval-reasoner", "ACT + reasoner (simulator)"),
    # with --oracle only: the search's ceiling around each base (simulator, oracle value)
    ("bc/eval-reasoner-oracle", "BC + reasoner (simulator, oracle)"),
    ("act-eval/eval-reasoner-oracle", "ACT + reasoner (simulator, oracle)"),
)


def report_baseline(folders: list[str]) -> int:
    """Index in ``folders`` (the columns that ran, in ``SETTINGS`` order) of the run the
    report pairs the others against: BC alone, else ACT alone, else the first. (It was
    always 1, BC's place after the expert's row: without the expert, or with BC alone,
    the report paired against another column, or failed.)

    Example:
        >>> report_baseline(["bc/eval-base", "bc/eval-reasoner-learned"])
        0
    """
    for base in ("bc/eval-base", "act-eval/eval-base"):
        if base in folders:
            return folders.index(base)
    return 0


def _cell(successes: int, episodes: int) -> str:
    low, high = wilson_interval(successes, episodes)
    rate = successes / episodes if episodes else float("nan")
    return f"{100 * rate:.0f} [{100 * low:.0f}, {100 * high:.0f}]"


def main_table(out: Path) -> tuple[str, dict]:
    """Markdown table (task rows, setting columns: success % [95% CI]) and its data."""
    results = {}
    for folder, label in SETTINGS:
        path = out / folder / "results.json"
        if path.exists():
            results[label] = json.loads(path.read_text())
    labels = list(results)
    tasks = sorted({t for r in results.values() for t in r["tasks"]})
    lines = [
        "| task | " + " | ".join(labels) + " |",
        "|---|" + "---:|" * len(labels),
    ]
    for task in tasks + ["overall"]:
        cells = []
        for label in labels:
            r = results[label]["overall"] if task == "overall" else results[label]["tasks"][task]
            cells.append(_cell(r["successes"], r["episodes"]))
        name = "**overall**" if task == "overall" else task.removesuffix("-v3")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    episodes = {label: results[label]["overall"]["episodes"] for label in labels}
    lines.append("")
    lines.append("episodes per setting: " + ", ".join(f"{k} {v}" for k, v in episodes.items()))
    data = {
        label: {
            "overall": results[label]["overall"],
            "tasks": {t: results[label]["tasks"][t] for t in tasks},
        }
        for label in labels
    }
    return "\n".join(lines) + "\n", data


def _shared_stages(cfg: MainTableConfig) -> list[Stage]:
    """The demonstrations (the pipeline's own ``collect`` stage, in the table's folder)
    and ACT trained on them."""
    out = Path(cfg.pipeline.out).resolve()
    demos = pipeline_stages(replace(cfg.pipeline, out=out))[0]
    stages = [demos]
    if "act" in cfg.bases:
        act = TrainLeRobotConfig(
            policy="act", data=demos.folder, out=out / "act", steps=cfg.act_steps
        )
        stages.append(
            Stage(
                "train-act",
                act.out,
                inputs=(("demos", demos.folder),),
                options={"act_steps": cfg.act_steps},
                run=lambda: train_lerobot(act),
            )
        )
    return stages


def run(cfg: MainTableConfig) -> None:
    out = Path(cfg.pipeline.out).resolve()
    shared = _shared_stages(cfg)
    columns = [  # every base's pipeline, checked before anything runs
        replace(
            cfg.pipeline,
            demos=shared[0].folder,
            base_policy=policy,
            base_args=json.dumps(base_args),
            evaluations=tuple(e for e in cfg.pipeline.evaluations if expert or e != "eval-expert"),
            out=out / name,
        )
        for name, policy, base_args, expert in (
            ("bc", "visuomotor", {}, True),
            ("act-eval", "lerobot", {"path": str(out / "act")}, False),
        )
        if name.removesuffix("-eval") in cfg.bases
    ]
    for stage, action in plan(shared, out):
        if action == "run":
            record_start(out, stage)
            stage.run()
        print(f"[{stage.name}] {'made' if action == 'run' else 'reused'} {stage.folder}")
    (out / "main_table_config.json").write_text(
        json.dumps(dataclasses.asdict(cfg), indent=2, default=str)
    )
    for pipeline in columns:
        print(f"[{pipeline.out.name}] the pipeline around {pipeline.base_policy}")
        run_pipeline(pipeline)
    settings = [(f, label) for f, label in SETTINGS if (out / f / "results.json").exists()]
    write_report(
        ReportConfig(
            runs=[out / f for f, _ in settings],
            names=[label for _, label in settings],
            baseline=report_baseline([f for f, _ in settings]),
            out=out / "report",
            title="Main table: two base policies, alone and with the reasoner",
            overwrite=True,
        )
    )
    table, data = main_table(out)
    (out / "main_table.md").write_text(table)
    (out / "main_table.json").write_text(json.dumps(data, indent=2))
    print(table)
    print(f"[report] {out / 'report' / 'report.md'}")


if __name__ == "__main__":
    run(tyro.cli(MainTableConfig, description=__doc__.split("\n\n")[0]))
