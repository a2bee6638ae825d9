"""The project's main job, as a pipeline of stages that later issues extend.

Today: collect scripted demonstrations of a suite (a LeRobot dataset), then evaluate the
scripted expert on the same suite (MCAP log, results table). Every stage writes into its
own folder under ``out`` and is skipped, or resumed, when run again.

Examples:
    >>> from vlar_torchrl.trainers.pipeline import PipelineConfig
    >>> PipelineConfig().stages
    ('collect', 'eval-expert')
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from vlar_torchrl.evaluation import EvalConfig, evaluate, format_table

from .collect import CollectConfig, collect

__all__ = ["PipelineConfig", "run_pipeline"]


@dataclass
class PipelineConfig:
    """The main job on a small default.

    Attributes:
        suite: tasks of every stage.
        demos_per_task: demonstrations collected per task.
        eval_episodes: evaluation episodes per task.
        num_envs: environments stepped together.
        seed: base seed of collection and evaluation.
        out: folder of the run; each stage writes a sub-folder.
    """

    suite: str = "mw-dev"
    demos_per_task: int = 5
    eval_episodes: int = 5
    num_envs: int = 4
    seed: int = 0
    out: Path = Path("runs/main")

    @property
    def stages(self) -> tuple[str, ...]:
        return ("collect", "eval-expert")


def run_pipeline(cfg: PipelineConfig, *, progress: bool = True) -> dict:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "pipeline.json").write_text(
        json.dumps({**dataclasses.asdict(cfg), "out": str(cfg.out)}, indent=2)
    )
    report: dict = {}

    demos = out / "demos"
    if (demos / "meta" / "info.json").exists():
        print(f"[collect] {demos} exists, skipping")
        report["collect"] = {"out": str(demos), "skipped": True}
    else:
        info = collect(
            CollectConfig(
                suite=cfg.suite,
                episodes_per_task=cfg.demos_per_task,
                out=demos,
                seed=cfg.seed,
                num_envs=cfg.num_envs,
            ),
            progress=progress,
        )
        print(
            f"[collect] {info['episodes']} episodes, {info['frames']} frames in "
            f"{info['seconds']:.1f} s ({info['frames_per_second']:.0f} frames/s) -> {demos}"
        )
        report["collect"] = info

    result = evaluate(
        EvalConfig(
            policy="expert",
            suite=cfg.suite,
            episodes=cfg.eval_episodes,
            seed=cfg.seed + 10_000,  # layouts unseen in the demonstrations
            num_envs=cfg.num_envs,
            out=out / "eval-expert",
        ),
        progress=progress,
    )
    print("[eval-expert]\n" + format_table(result))
    report["eval-expert"] = result["overall"]
    return report
