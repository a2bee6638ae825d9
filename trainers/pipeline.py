"""The project's main job: a declared graph of stages (:mod:`.stage_graph`), reused or run.

The stages, each in a folder of its own under ``out``:

================================  =================================================
``collect`` -> ``demos``           scripted demonstrations of the suite (LeRobot)
``eval-expert``                    the scripted expert, the reference row
``train-policy`` -> ``policy``     the visuomotor base, behaviour-cloned (BC only)
``collect-rollouts``               the base's own episodes (a TorchRL collector)
``train-rollout-policy``           a state policy distilled from them, which plays
                                   the base inside the world models (bases that
                                   read the camera, horizon search only)
``collect-rollout-policy-...``     its own episodes, for the world model
``collect-success-region``         the expert across the success region's boundary
``fit-prior`` -> ``prior``         the KDE action prior (eq. 6)
``train-value`` -> ``value``       the progress value (sec. 3.4)
``train-world-model``              the state world model on all of the above
``collect-search-episodes``        the reasoner searching with that model
``retrain-world-model``            the model trained again with them
``eval-base``, ``eval-reasoner``   the base, and the reasoner on the simulator with
``eval-reasoner-learned``          the learned value, and on the learned world model
``eval-reasoner-oracle``           (and, if asked, the simulator with the oracle)
================================  =================================================

Each stage declares its inputs (the folders it reads) and the options it reads, and
:func:`~vlar_torchrl.trainers.stage_graph.plan` checks all of them before anything is
written: a stage is reused only where its options and inputs match its record, and a
changed option is refused, naming it and the fix. Every layout seed is an offset of
``seed`` in :data:`~vlar_torchrl.trainers.pipeline_stages.SEEDS`.

Examples:
    >>> from vlar_torchrl.trainers.pipeline import PipelineConfig
    >>> cfg = PipelineConfig(steps=TrainingSteps(policy=500), evaluations=("eval-base",))
    >>> cfg.steps.policy, cfg.compute.workers, cfg.evaluations
    (500, 2, ('eval-base',))
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch

from vlar_torchrl.benchmarks import DEFAULT_BENCHMARK, get_benchmark
from vlar_torchrl.policies.registry import parse_json_object

from .collect import CollectConfig
from .look_ahead import SIMULATOR_CONTINUATIONS
from .pipeline_evaluations import COLUMN_NAMES, compare_columns
from .pipeline_stages import pipeline_stages
from .stage_graph import plan, record_start
from .success_region import check_success_region_benchmark

__all__ = ["Compute", "PipelineConfig", "TrainingSteps", "run_pipeline"]

EVALUATIONS = ("eval-expert", "eval-base", "eval-reasoner", "eval-reasoner-learned")


@dataclass
class TrainingSteps:
    """Optimiser steps of each trained part.

    Attributes:
        policy: the visuomotor base policy (behaviour cloning).
        value: the progress value.
        world_model: the state world model (each of its trainings).
        rollout_policy: the state rollout policy distilled from the base's rollouts.
    """

    policy: int = 3000
    value: int = 3000
    world_model: int = 5000
    rollout_policy: int = 2000


@dataclass
class Compute:
    """How the stages run.

    Workers and backend never change what a stage makes (the same episodes for any
    number), so a run resumes on other ones. The batch of environments can change a
    learned policy's episodes, and the math threads a trained part's last bits: the
    stages that depend on them record them, and refuse another value.

    Attributes:
        num_envs: environments stepped together.
        workers: worker processes (or Ray tasks) of the evaluations and collections.
        backend: where evaluation episodes run (``serial``, ``process``, ``ray``).
        train_threads: math threads of the training stages: fixed, not the core count,
            so a run trains the same weights on any machine of its kind (BC's weights
            differ by 3.2e-7 between 1 and 2 threads; 2 trained 1.47 times as fast as 1 on
            2 cores, ``bench/pipeline_cores.py``).
    """

    num_envs: int = 4
    workers: int = 2
    backend: Literal["serial", "process", "ray"] = "process"
    train_threads: int = 2


@dataclass
class PipelineConfig:
    """The main job on a small default.

    Attributes:
        suite: tasks of every stage.
        benchmark: the benchmark of every stage (``metaworld``, ``point-mass``, a
            registered name or an import path), see :mod:`vlar_torchrl.benchmarks`.
        seed: base seed of every stage's layouts (:data:`~.pipeline_stages.SEEDS`) and
            trainings.
        out: folder of the run; each stage writes a sub-folder.
        demos: an existing demonstration dataset (LeRobot folder, ``vlar collect``) to use
            instead of collecting ``demos_per_task`` into ``out/demos``, so that several
            runs (one per base policy) share the same demonstrations.
        demos_per_task: demonstrations collected per task.
        eval_episodes: evaluation episodes per task (a rerun with more extends every
            evaluation with the next layouts).
        max_steps: episode step limit of the evaluations and collections.
        base_policy: the base policy the reasoner wraps: ``"visuomotor"`` (trained here
            on the demonstrations) or any registered name (``"drifting-expert"``...).
        base_args: its factory's options, a JSON object (for ``"visuomotor"``, the
            trained folder is filled in).
        reasoner_args: options of the ``reasoner`` policy, a JSON object: by default
            (``{}``) the horizon search, gated where its value is learned (a correction
            replaces the base's action only where the value mixed with the outcome gains
            more than 0.1; ungated it broke 19 of 40 layouts with this job's value,
            BENCHMARKS.md; :meth:`~vlar_torchrl.search.config.HorizonConfig.for_value`),
            or ``{"planner": "paper"}`` (Algorithm 1 as written).
        simulator_continuation: who continues the simulator columns' branches after each
            held correction: ``"rollout-policy"`` (the distilled state policy, as in the
            learned world model) or ``"base"`` (the base itself on rendered frames, about
            4 times the decision cost).
        rollouts_per_task: the base's episodes per task, for the world model, the
            value's AUROC and the rollout policy.
        rollout_policy_episodes_per_task: the rollout policy's own episodes per task,
            for the world model (0: none).
        success_region_episodes_per_task: the scripted expert's episodes per task with
            held corrections, past their first success, for the world model's success
            head (0: none; Meta-World only).
        search_episodes_per_task: the reasoner's own episodes per task, searching with
            the first learned world model, which is then trained again with them (0:
            none).
        steps: optimiser steps of each trained part.
        compute: environments, workers, backend and threads.
        evaluations: the evaluation stages of this run (``eval-base`` always: every
            reasoner column pairs with it); ``eval-reasoner-oracle`` adds the simulator
            with the oracle value. A later run with more adds them on the same layouts.
    """

    suite: str = "mw-dev"
    benchmark: str = DEFAULT_BENCHMARK
    seed: int = 0
    out: Path = Path("runs/main")
    demos: Path | None = None
    demos_per_task: int = 5
    eval_episodes: int = 5
    max_steps: int = 300
    base_policy: str = "visuomotor"
    base_args: str = "{}"
    reasoner_args: str = "{}"
    simulator_continuation: Literal["rollout-policy", "base"] = "rollout-policy"
    rollouts_per_task: int = 3
    rollout_policy_episodes_per_task: int = 10
    # 25 and 5: the gated recipe of BENCHMARKS.md, chosen on development layouts
    success_region_episodes_per_task: int = 25
    search_episodes_per_task: int = 5
    steps: TrainingSteps = field(default_factory=TrainingSteps)
    compute: Compute = field(default_factory=Compute)
    evaluations: tuple[str, ...] = EVALUATIONS

    def __post_init__(self):
        for name in ("demos_per_task", "eval_episodes", "max_steps", "rollouts_per_task"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "rollout_policy_episodes_per_task",
            "success_region_episodes_per_task",
            "search_episodes_per_task",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name, value in dataclasses.asdict(self.steps).items():
            if value < 1:
                raise ValueError(f"steps.{name} must be >= 1, got {value}")
        if self.compute.train_threads < 1 or self.compute.workers < 1:
            raise ValueError("compute.train_threads and compute.workers must be >= 1")
        check_success_region_benchmark(self.success_region_episodes_per_task, self.benchmark)
        if self.simulator_continuation not in SIMULATOR_CONTINUATIONS:
            raise ValueError(
                f"simulator_continuation={self.simulator_continuation!r}: choose one of "
                f"{', '.join(SIMULATOR_CONTINUATIONS)}"
            )
        known = (*EVALUATIONS, "eval-reasoner-oracle")
        unknown = [e for e in self.evaluations if e not in known]
        if unknown or "eval-base" not in self.evaluations:
            raise ValueError(
                f"evaluations={list(self.evaluations)}: choose among {list(known)}, with "
                "eval-base among them (every reasoner column pairs with it)"
            )
        self.evaluations = tuple(e for e in known if e in self.evaluations)  # in order
        self.json_args("base_args"), self.json_args("reasoner_args")

    def json_args(self, name: str) -> dict:
        return parse_json_object(getattr(self, name), name)

    def env_config(self, **options):
        """The benchmark's env config with ``max_steps`` and ``options`` set."""
        return get_benchmark(self.benchmark).config_type(max_steps=self.max_steps, **options)

    def episodes_config(self, policy, policy_args, episodes_per_task, out, seed, env):
        """A training-data collection of the run: ``policy`` on its suite, every episode
        kept whatever its outcome, one attempt per layout."""
        return CollectConfig(
            suite=self.suite,
            policy=policy,
            policy_args=json.dumps(policy_args, sort_keys=True),
            keep="all",
            episodes_per_task=episodes_per_task,
            max_attempts=1,
            out=out,
            seed=seed,
            num_envs=self.compute.num_envs,
            benchmark=self.benchmark,
            env=env,
            workers=self.compute.workers,
        )


def run_pipeline(cfg: PipelineConfig, *, progress: bool = True) -> dict:
    """Run (or reuse, or resume) every stage of ``cfg``; returns what each stage
    reported. Every stage is checked against its record before any runs."""
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.compute.train_threads)
    try:
        get_benchmark(cfg.benchmark).resolve_tasks(cfg.suite)  # an unknown task, now
        stages = pipeline_stages(cfg, progress)
        out = Path(cfg.out).resolve()
        steps = plan(stages, out)  # raises before anything is written
        out.mkdir(parents=True, exist_ok=True)
        record = {**dataclasses.asdict(cfg), "out": str(cfg.out)}
        tmp = out / "pipeline.json.tmp"
        tmp.write_text(json.dumps(record, indent=2, default=str))
        tmp.replace(out / "pipeline.json")
        report: dict = {}
        for stage, action in steps:
            if action == "reuse":
                print(f"[{stage.name}] reused {stage.folder} (same options and inputs)")
                report[stage.name] = {"out": str(stage.folder), "reused": True}
                continue
            record_start(out, stage)
            report[stage.name] = stage.run()
        evaluated = [s.name for s in stages if s.name in COLUMN_NAMES]
        report.update(compare_columns(out, evaluated))
        return report
    finally:
        torch.set_num_threads(threads)  # the caller's, as it was
