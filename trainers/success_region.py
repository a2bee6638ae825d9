"""The pipeline's stage that shows the world model's success head both sides of success.

The learned world model says whether a branch of the search succeeds, and the search
takes a correction over the base's own action where it does. Success in Meta-World is a
sharp region of the state (reach: the gripper's centre within 5 cm of the goal), and the
demonstrations, the base's rollouts and the search's own episodes end a few steps after
their first success: the head sees the region's edge from the directions the expert
approached it, and a handful of successes per episode. On the search's branches around
BC, whose arm hovers a few millimetres outside the region, it said success for none of
the corrections that the simulator says succeed (probabilities of 0.01 to 0.03,
BENCHMARKS.md section 5, "The success region").

``collect-success-region`` collects, in the simulator and without rendering, episodes of
the benchmark's scripted expert with held corrections in random directions
(:class:`~vlar_torchrl.policies.held_correction.HeldCorrection`) that go on
``steps_after_success`` steps after their first success: the corrections push the arm
(or the object) out of the success region and the expert brings it back, so the data
crosses the region's boundary many times, from many directions, each step labelled by
the simulator. The world model trains on them with the rest of its data.

Example:
    >>> from vlar_torchrl.trainers.success_region import SuccessRegionConfig
    >>> SuccessRegionConfig().policy_args()
    {'policy': 'expert', 'scale': 0.5, 'hold': 6, 'period': 12, 'rate': 0.7}
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from vlar_torchrl.benchmarks import DEFAULT_BENCHMARK

from .collect import collect

__all__ = [
    "SUCCESS_REGION_SEED_OFFSET",
    "SuccessRegionConfig",
    "check_success_region_benchmark",
    "collect_success_region",
]

#: the success region's episodes are on layouts ``seed + 45000`` on: unseen in the
#: demonstrations (``seed`` on), the evaluations (``seed + 20000`` on), the base's
#: rollouts (``seed + 30000`` on), the rollout policy's (``seed + 32000`` on) and the
#: search's own episodes (``seed + 38000`` on)
SUCCESS_REGION_SEED_OFFSET = 45_000


@dataclass(frozen=True)
class SuccessRegionConfig:
    """How the success region's episodes are played.

    Attributes:
        steps_after_success: steps an episode goes on after its first success.
        scale: norm of a held correction (action units; the search's own, 0.5).
        hold: steps a correction is held.
        period: a correction may start every ``period`` steps.
        rate: the share of periods that get one.
    """

    steps_after_success: int = 40
    scale: float = 0.5
    hold: int = 6
    period: int = 12
    rate: float = 0.7

    def __post_init__(self):
        if self.steps_after_success < 1:
            raise ValueError(
                f"steps_after_success must be >= 1 (the episodes are about what follows "
                f"success), got {self.steps_after_success}"
            )

    def policy_args(self) -> dict:
        """The ``held-correction`` options around the scripted expert."""
        return {
            "policy": "expert",
            "scale": self.scale,
            "hold": self.hold,
            "period": self.period,
            "rate": self.rate,
        }


def check_success_region_benchmark(episodes_per_task: int, benchmark: str) -> None:
    """Refuse success-region episodes on a benchmark other than Meta-World: the
    ``held-correction`` policy wraps the registry's ``"expert"``, Meta-World's scripted one."""
    if episodes_per_task and benchmark != DEFAULT_BENCHMARK:
        raise ValueError(
            f"success_region_episodes_per_task needs Meta-World's scripted expert; the "
            f"benchmark {benchmark!r} has none there: set it to 0 "
            "(--success-region-episodes-per-task 0)"
        )


def collect_success_region(
    cfg, out: Path, progress: bool, region: SuccessRegionConfig | None = None
) -> Path | None:
    """Collect (or keep) ``cfg.success_region_episodes_per_task`` episodes per task into
    ``out`` (``cfg``: the run's :class:`~vlar_torchrl.trainers.pipeline.PipelineConfig`);
    the dataset's folder, or ``None`` when none are asked for."""
    if cfg.success_region_episodes_per_task == 0:
        print("[collect-success-region] not needed (success_region_episodes_per_task 0)")
        return None
    if (out / "meta" / "info.json").exists():
        print(f"[collect-success-region] {out} exists, skipping")
        return out
    check_success_region_benchmark(cfg.success_region_episodes_per_task, cfg.benchmark)
    region = region or SuccessRegionConfig()
    info = collect(
        cfg.episodes_config(
            "held-correction",
            region.policy_args(),
            cfg.success_region_episodes_per_task,
            out,
            cfg.seed + SUCCESS_REGION_SEED_OFFSET,
            cfg.env_config(render=False, steps_after_success=region.steps_after_success),
        ),
        progress=progress,
    )
    print(
        f"[collect-success-region] {info['episodes']} episodes of the expert with held "
        f"corrections, {region.steps_after_success} steps past success "
        f"({info['success_rate']:.0%} successful), {info['frames']} frames -> {out}"
    )
    return out
