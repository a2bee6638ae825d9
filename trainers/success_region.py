"""The pipeline's stage that shows the world model's success head both sides of success.

The learned world model's success head sees the sharp region of success (reach: the
gripper within 5 cm of the goal) only from where the expert approached it, and missed
every success of the search's corrections around BC; these episodes cross its edge.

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

from vlar_torchrl.benchmarks import DEFAULT_BENCHMARK

__all__ = ["SuccessRegionConfig", "check_success_region_benchmark"]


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
