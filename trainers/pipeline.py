"""The project's main job, as a pipeline of stages that later issues extend.

Stages: collect scripted demonstrations of a suite (a LeRobot dataset); evaluate the
scripted expert; train the visuomotor base policy on the demonstrations by behaviour
cloning; collect the base policy's own episodes with a TorchRL collector and split them
into failures and successes; fit the KDE action prior, train the state progress value
(scored by AUROC on the base policy's final states) and the state world model (on the
demonstrations, the base policy's episodes, under the horizon search around a base
that sees the camera the episodes of the state rollout policy distilled from it, and
optionally the scripted expert's episodes across the success region's boundary);
evaluate the base policy, the reasoner around it on the simulator world model with the
learned value, and the reasoner on the learned world model and learned value, all on the
same layouts; print them side by side with paired outcomes. Every stage writes into its
own folder under ``out`` and is skipped, or resumed, when run again: an evaluation (or
the search's episodes) only with the trained parts it started with
(``out/inputs/STAGE.json``, :mod:`vlar_torchrl.trainers.stage_inputs`).

Examples:
    >>> from vlar_torchrl.trainers.pipeline import PipelineConfig
    >>> PipelineConfig().stages  # doctest: +NORMALIZE_WHITESPACE
    ('collect', 'eval-expert', 'train-policy', 'collect-rollouts', 'train-rollout-policy',
     'collect-rollout-policy-episodes', 'collect-success-region', 'fit-prior', 'train-value',
     'train-world-model', 'collect-search-episodes', 'retrain-world-model', 'eval-base',
     'eval-reasoner', 'eval-reasoner-learned')
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch

from vlar_torchrl.benchmarks import DEFAULT_BENCHMARK, get_benchmark
from vlar_torchrl.policies.registry import parse_json_object
from vlar_torchrl.prior import KDEPriorConfig

from .collect import CollectConfig, collect, split_by_outcome
from .imagination import (
    SIMULATOR_CONTINUATIONS,
    collect_rollout_policy_episodes,
    simulator_options,
    train_rollout_policy,
)
from .pipeline_evaluations import evaluate_columns, evaluate_expert
from .policy import TrainPolicyConfig, train_policy
from .prior import FitPriorConfig, fit_prior
from .success_region import check_success_region_benchmark, collect_success_region
from .value import TrainValueConfig, train_value
from .world_model_stages import train_world_models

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
        base_policy: the base policy the reasoner wraps: ``"visuomotor"`` (trained here
            on the demonstrations) or any registered name (``"drifting-expert"``...).
        base_args: its factory's options, a JSON object string (for ``"visuomotor"``,
            the trained folder is filled in).
        policy_steps: behaviour-cloning steps of the visuomotor base policy.
        value_steps: training steps of the progress value.
        world_model_steps: training steps of the state world model.
        world_model_per_task: the state world model is conditioned on the task (the
            instruction's one-hot; ``False``: task-blind, as before).
        rollouts_per_task: episodes of the base policy collected per task (with a TorchRL
            collector) for the world model, the value's AUROC and the rollout
            policy.
        rollout_policy_steps: training steps of the rollout policy: a state policy
            distilled from the base's own rollouts (their actions are the base's), which
            acts inside the world models in the base's place when the reasoner runs the
            horizon search (neither world model renders the images the base reads).
            Trained only for a base that sees the camera (the visuomotor BC, LeRobot's
            ACT) and the horizon search.
        rollout_policy_episodes_per_task: episodes of that rollout policy collected per
            task in the simulator (it reads the state alone: the env does not render),
            added to the world model's training data: the states the search's
            look-ahead visits (:mod:`vlar_torchrl.trainers.imagination`). 0: none.
        success_region_episodes_per_task: episodes per task of the scripted expert with
            held corrections, going on past their first success, collected in the
            simulator for the world model's success head: the data crosses the success
            region's boundary from many directions (``collect-success-region``,
            :mod:`vlar_torchrl.trainers.success_region`). 0: none.
        search_episodes_per_task: episodes of the reasoner itself, searching with the
            learned world model and value (``reasoner_args``), collected per task on
            training layouts (``seed + 38000`` on) once the world model is trained; the
            world model is then trained again with them (``world-model``; the first one
            stays in ``world-model-first``): the corrections the search chose, labelled by
            what really followed (:mod:`vlar_torchrl.trainers.search_episodes`). 0: none.
        reasoner_args: options of the ``reasoner`` policy factory, a JSON object string:
            the horizon search gated by the value's margin (the default, with the
            rollout policy trained here), ``{}`` (the horizon search at its defaults) or
            ``{"planner": "paper"}`` (Algorithm 1 as written).
        simulator_continuation: who continues the branches of the reasoner columns on
            the simulator (``eval-reasoner``, ``eval-reasoner-oracle``) after each held
            correction: ``"rollout-policy"`` (the distilled state policy, as in the
            learned world model) or ``"base"`` (the base itself, on frames the simulator
            renders for each branch; about 4 times the decision cost), see
            :func:`~vlar_torchrl.trainers.imagination.simulator_options`.
        max_steps: episode step limit of the evaluations.
        backend: where evaluation episodes run (``serial``, ``process``, ``ray``), see
            :class:`~vlar_torchrl.evaluation.EvalConfig`.
        workers: worker processes (or Ray tasks) of the evaluations, and processes of the
            training-data collections (their tasks side by side: the same episodes for
            any number).
        train_threads: math threads of the training stages (the workers take their share,
            :func:`~vlar_torchrl.worker_processes.worker_threads`). Fixed, not the core
            count, so a run trains the same weights on any machine of its kind (BC's
            differ by 3.2e-7 between 1 and 2 threads; 2 trained 1.47 times as fast on
            2 cores, ``bench/pipeline_cores.py``).
        out: folder of the run; each stage writes a sub-folder.
        demos: an existing demonstration dataset (LeRobot folder, ``vlar collect``) to
            use instead of collecting ``demos_per_task`` into ``out/demos``: several
            runs (one per base policy) then share the same demonstrations.
        eval_expert: evaluate the scripted expert (the reference row); off when another
            run on the same layouts has it.
        benchmark: the benchmark of every stage (``metaworld``, ``point-mass``, a
            registered name or an import path), see :mod:`vlar_torchrl.benchmarks`.
        eval_oracle: also evaluate the reasoner on the simulator with the oracle value
            (``eval-reasoner-oracle``): what the search can do around this base when
            neither the world model nor the value is learned, the ceiling of the other
            two reasoner columns.
        skip: evaluation stages left out of this run (``"eval-expert"``,
            ``"eval-reasoner"``...), to run the columns in the order they are needed; a
            later run without them adds them, on the same layouts. ``eval-base`` always
            runs: every reasoner column is paired with it.
    """

    suite: str = "mw-dev"
    demos_per_task: int = 5
    eval_episodes: int = 5
    num_envs: int = 4
    seed: int = 0
    base_policy: str = "visuomotor"
    base_args: str = "{}"
    policy_steps: int = 3000
    value_steps: int = 3000
    world_model_steps: int = 5000
    world_model_per_task: bool = True
    rollouts_per_task: int = 3
    rollout_policy_steps: int = 2000
    rollout_policy_episodes_per_task: int = 10
    # 25 and 5: the gated recipe of BENCHMARKS.md section 5, chosen on development layouts
    success_region_episodes_per_task: int = 25
    search_episodes_per_task: int = 5
    # the horizon search, gated: a correction replaces the base's action only where the
    # value mixed with the outcome (value_weight 0.5) gains more than 0.1. Ungated it
    # broke 19 of 40 layouts with this job's value; Algorithm 1 (``{"planner":
    # "paper"}``) broke 2 and 4, the gated search none (BENCHMARKS.md section 5)
    reasoner_args: str = '{"horizon": {"value_weight": 0.5, "min_improvement": 0.1}}'
    simulator_continuation: Literal["rollout-policy", "base"] = "rollout-policy"
    max_steps: int = 300
    backend: Literal["serial", "process", "ray"] = "process"
    workers: int = 2
    train_threads: int = 2
    out: Path = Path("runs/main")
    demos: Path | None = None
    eval_expert: bool = True
    benchmark: str = DEFAULT_BENCHMARK
    eval_oracle: bool = False
    skip: tuple[str, ...] = ()

    def __post_init__(self):
        for name in (
            "rollout_policy_episodes_per_task",
            "success_region_episodes_per_task",
            "search_episodes_per_task",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        # before any stage runs, not after the base is trained
        check_success_region_benchmark(self.success_region_episodes_per_task, self.benchmark)
        if self.train_threads < 1:
            raise ValueError(f"train_threads must be >= 1, got {self.train_threads}")
        if self.simulator_continuation not in SIMULATOR_CONTINUATIONS:
            raise ValueError(
                f"simulator_continuation={self.simulator_continuation!r}: choose one of "
                f"{', '.join(SIMULATOR_CONTINUATIONS)}"
            )
        evaluations = [s for s in self.all_stages() if s.startswith("eval-")]
        unknown = [s for s in self.skip if s not in evaluations or s == "eval-base"]
        if unknown:
            raise ValueError(
                f"skip={list(self.skip)}: {unknown} cannot be skipped; the evaluations that "
                f"can are {[s for s in evaluations if s != 'eval-base']}"
            )

    @property
    def stages(self) -> tuple[str, ...]:
        """The stages this config runs, in order."""
        return tuple(s for s in self.all_stages() if s not in self.skip)

    def all_stages(self) -> tuple[str, ...]:
        """Every stage of the pipeline, ``skip`` aside."""
        learn = (
            "collect",
            "eval-expert",
            "train-policy",
            "collect-rollouts",
            "train-rollout-policy",
            "collect-rollout-policy-episodes",
            "collect-success-region",
            "fit-prior",
            "train-value",
            "train-world-model",
        )
        if self.search_episodes_per_task:
            learn += ("collect-search-episodes", "retrain-world-model")
        evaluate = ("eval-base", "eval-reasoner", "eval-reasoner-learned")
        return learn + evaluate + (("eval-reasoner-oracle",) if self.eval_oracle else ())

    def json_args(self, name: str) -> dict:
        return parse_json_object(getattr(self, name), name)

    def env_config(self, **options):
        """The benchmark's env config with ``max_steps`` and ``options`` set."""
        return get_benchmark(self.benchmark).config_type(max_steps=self.max_steps, **options)

    def episodes_config(
        self,
        policy: str,
        policy_args: dict,
        episodes_per_task: int,
        out: Path,
        seed: int,
        env,
        append: bool = False,
    ) -> CollectConfig:
        """The collection of one of the run's training-data stages (the base's rollouts,
        the rollout policy's, the success region's, the search's own episodes): ``policy``
        on this run's suite and benchmark, every episode kept whatever its outcome, one
        attempt per layout."""
        return CollectConfig(
            suite=self.suite,
            policy=policy,
            policy_args=json.dumps(policy_args, sort_keys=True),
            keep="all",
            episodes_per_task=episodes_per_task,
            max_attempts=1,
            out=out,
            append=append,
            seed=seed,
            num_envs=self.num_envs,
            benchmark=self.benchmark,
            env=env,
            workers=self.workers,
        )


def run_pipeline(cfg: PipelineConfig, *, progress: bool = True) -> dict:
    """Run (or resume) every stage of ``cfg``; returns what each stage reported."""
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.train_threads)
    try:
        return _run_stages(cfg, progress)
    finally:
        torch.set_num_threads(threads)  # the caller's, as it was


def _run_stages(cfg: PipelineConfig, progress: bool) -> dict:
    base_args, reasoner_args = cfg.json_args("base_args"), cfg.json_args("reasoner_args")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "pipeline.json").write_text(
        json.dumps({**dataclasses.asdict(cfg), "out": str(cfg.out)}, indent=2, default=str)
    )
    report: dict = {}
    demos = out / "demos" if cfg.demos is None else Path(cfg.demos)
    if cfg.demos is not None and not (demos / "meta" / "info.json").exists():
        raise FileNotFoundError(
            f"demos={demos} is not a LeRobot dataset (no meta/info.json); collect one with "
            "`vlar collect`, or leave demos unset to collect into the run's folder"
        )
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
                benchmark=cfg.benchmark,
                workers=cfg.workers,
            ),
            progress=progress,
        )
        print(
            f"[collect] {info['episodes']} episodes, {info['frames']} frames in "
            f"{info['seconds']:.1f} s ({info['frames_per_second']:.0f} frames/s) -> {demos}"
        )
        report["collect"] = info

    if "eval-expert" in cfg.skip:
        print("[eval-expert] skipped this run (skip)")
    elif cfg.eval_expert:
        report["eval-expert"] = evaluate_expert(cfg, out, progress)
    else:
        print("[eval-expert] off (eval_expert=False)")

    if cfg.base_policy == "visuomotor":
        policy = out / "policy"
        if (policy / "model.safetensors").exists():
            print(f"[train-policy] {policy} exists, skipping")
        else:
            info = train_policy(
                TrainPolicyConfig(data=(demos,), out=policy, steps=cfg.policy_steps, seed=cfg.seed),
                progress=progress,
            )
            print(
                f"[train-policy] {info['seconds']:.0f} s, held-out action MSE "
                f"{info['val_action_mse']:.4f} (mean action "
                f"{info['val_action_mse_mean_baseline']:.4f}) -> {policy}"
            )
        base_args = {**base_args, "path": str(policy)}

    rollouts, split = out / "rollouts", out / "rollouts-split"
    if (rollouts / "meta" / "info.json").exists():
        print(f"[collect-rollouts] {rollouts} exists, skipping")
    else:
        info = collect(
            cfg.episodes_config(
                cfg.base_policy,
                base_args,
                cfg.rollouts_per_task,
                rollouts,
                cfg.seed + 30_000,
                cfg.env_config(),
            ),
            progress=progress,
        )
        print(
            f"[collect-rollouts] {info['episodes']} episodes of {cfg.base_policy} "
            f"({info['success_rate']:.0%} successful), {info['frames']} frames -> {rollouts}"
        )
    if not split.exists():
        split_by_outcome(rollouts, split)
    failures = split / "failures"
    report["collect-rollouts"] = {"out": str(rollouts), "failures": failures.exists()}
    rollout_args = train_rollout_policy(
        cfg, base_args, rollouts, out / "rollout-policy", reasoner_args, progress
    )
    imagined = collect_rollout_policy_episodes(
        cfg, rollout_args, out / "rollout-policy-episodes", progress
    )
    report["collect-rollout-policy-episodes"] = {"out": None if imagined is None else str(imagined)}
    region = collect_success_region(cfg, out / "success-region", progress)
    report["collect-success-region"] = {"out": None if region is None else str(region)}

    prior = out / "prior"
    if (prior / "prior.safetensors").exists():
        print(f"[fit-prior] {prior} exists, skipping")
    else:
        info = fit_prior(
            FitPriorConfig(dataset=demos, out=prior, prior=KDEPriorConfig(per_task=True))
        )
        print(f"[fit-prior] {sum(info['num_points'])} actions, dim {info['dim']} -> {prior}")
    report["fit-prior"] = {"out": str(prior)}

    value = out / "value"
    if (value / "model.safetensors").exists():
        print(f"[train-value] {value} exists, skipping")
    else:
        info = train_value(
            TrainValueConfig(
                data=demos,
                out=value,
                rollouts=(rollouts,),
                steps=cfg.value_steps,
            ),
            progress=progress,
        )
        scored = info["rollouts"]
        print(
            f"[train-value] held-out Spearman {info['val_spearman']:.3f}; AUROC of the final "
            f"states of {scored['episodes']} base-policy episodes ({scored['successes']} "
            f"successful) {scored['auroc']:.3f} -> {value}"
        )
    world_model_data = (demos, rollouts) + tuple(d for d in (imagined, region) if d is not None)
    parts = {"prior": str(prior), "base": cfg.base_policy, "base_args": base_args}
    common = {**parts, "value": str(value), **rollout_args}
    world_model = train_world_models(
        cfg, out, world_model_data, {**common, **reasoner_args}, progress
    )
    # the simulator's branches: continued by the rollout policy or by the base itself
    simulator = {**parts, **simulator_options(cfg.simulator_continuation, rollout_args)}

    # the base policy and the reasoners see the same layouts, unseen in the demonstrations
    columns = {
        "eval-base": (cfg.base_policy, base_args),
        "eval-reasoner": ("reasoner", {**simulator, "value": str(value), **reasoner_args}),
        "eval-reasoner-learned": (
            "reasoner",
            {**common, "world_model": str(world_model), **reasoner_args},
        ),
    }
    if cfg.eval_oracle:
        columns["eval-reasoner-oracle"] = (
            "reasoner",
            {**simulator, "value": "oracle", **reasoner_args},
        )
    report.update(evaluate_columns(cfg, out, columns, progress))
    return report
