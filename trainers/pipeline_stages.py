"""The main job's stages, declared once: each one's folder, inputs, options and step.

:func:`pipeline_stages` lists the stages a :class:`~vlar_torchrl.trainers.pipeline.
PipelineConfig` runs, in order, as :class:`~vlar_torchrl.trainers.stage_graph.Stage`
objects: the one reuse rule of :mod:`~vlar_torchrl.trainers.stage_graph` then holds for
all of them. Every stage's layouts are an offset of the run's seed in :data:`SEEDS`, the
one table of them.

Example:
    >>> from pathlib import Path
    >>> from vlar_torchrl.trainers.pipeline import PipelineConfig
    >>> stages = pipeline_stages(PipelineConfig(out=Path("runs/x")))
    >>> [s.name for s in stages][:4], SEEDS["eval"]
    (['collect', 'eval-expert', 'train-policy', 'collect-rollouts'], 20000)
    >>> dict(stages[2].inputs)["demos"].name, stages[2].options
    ('demos', {'steps.policy': 3000, 'seed': 0, 'train_threads': 2})
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path

from vlar_torchrl.components.policy_args import ReasonerPolicyArgs
from vlar_torchrl.policies.visuomotor import VisuomotorConfig
from vlar_torchrl.prior import KDEPriorConfig

from .collect import CollectConfig, collect
from .look_ahead import reads_frames, simulator_options
from .pipeline_evaluations import evaluate_column
from .policy import TrainPolicyConfig, train_policy
from .prior import FitPriorConfig, fit_prior
from .stage_graph import Stage
from .success_region import SuccessRegionConfig
from .value import TrainValueConfig, train_value
from .world_model import TrainWorldModelConfig, train_world_model

__all__ = ["SEEDS", "pipeline_stages", "worse_than_copying"]

#: every stage's layouts, as offsets of the run's seed: no two stages share a layout
#: (the evaluations share theirs, so that they pair by layout)
SEEDS = {
    "collect": 0,
    "eval": 20_000,
    "collect-rollouts": 30_000,
    "collect-rollout-policy-episodes": 32_000,
    "collect-search-episodes": 38_000,
    "collect-success-region": 45_000,
}


@dataclass
class _Graph:
    """The stages declared so far, and what the later ones read of the earlier ones."""

    cfg: object
    progress: bool
    out: Path = field(init=False)
    stages: list = field(default_factory=list)

    def __post_init__(self):
        self.out = Path(self.cfg.out).resolve()  # one folder, however it is named
        self.seeds = {name: self.cfg.seed + offset for name, offset in SEEDS.items()}
        cfg = self.cfg
        self.where = {"suite": cfg.suite, "benchmark": cfg.benchmark, "max_steps": cfg.max_steps}
        self.threads = {"train_threads": cfg.compute.train_threads}
        self.reasoner_args = cfg.json_args("reasoner_args")

    def add(self, name, folder, inputs=(), options=None, run=None, **kw) -> Path:
        self.stages.append(Stage(name, folder, tuple(inputs), dict(options or {}), run, **kw))
        return folder

    def collection(self, name, folder, policy, args, episodes, options, what, inputs=(), **env):
        """A stage collecting ``episodes`` per task of ``policy`` (its ``args`` reading the
        folders ``inputs``) on its own layouts, in the env ``env`` configures."""
        seed = self.seeds[name]
        run = self.cfg.episodes_config(
            policy, args, episodes, folder, seed, self.cfg.env_config(**env)
        )
        options = {**self.where, **options, "seed": seed, "num_envs": run.num_envs}
        step = _collect(name, run, what, self.progress)
        return self.add(name, folder, inputs=inputs, options=options, run=step)


def _collect(stage: str, run: CollectConfig, what: str, progress: bool):
    """The step of a collection stage: collect ``run``, print what it kept."""

    def step():
        info = collect(run, progress=progress)
        rate = info.get("success_rate")
        kept = "" if rate is None else f" ({rate:.0%} successful)"
        print(
            f"[{stage}] {info['episodes']} episodes of {what}{kept}, {info['frames']} frames "
            f"-> {run.out}"
        )
        return info

    return step


def _train(stage: str, train, describe, out: Path):
    """The step of a training stage: ``train()``, then one line ``describe(info)``."""

    def step():
        info = train()
        print(f"[{stage}] {describe(info)} -> {out}")
        return info

    return step


def _is_folder(value) -> bool:
    return isinstance(value, str) and Path(value).is_dir()


def pipeline_stages(cfg, progress: bool = True) -> list[Stage]:
    """The stages the pipeline ``cfg`` runs, in order, each with its folder, inputs and
    options (:class:`~vlar_torchrl.trainers.pipeline.PipelineConfig`)."""
    graph = _Graph(cfg, progress)
    demos = _demonstrations(graph)
    base = _base(graph, demos)
    data = _world_model_data(graph, demos, base)
    learned = _learned_parts(graph, demos, base, data)
    _evaluations(graph, base, learned)
    return graph.stages


def _demonstrations(graph: _Graph) -> Path:
    """``collect`` (or the dataset given as ``demos``) and the expert's reference row."""
    cfg, out = graph.cfg, graph.out
    if cfg.demos is not None:
        demos = graph.add("collect", Path(cfg.demos).resolve(), external=True)
    else:
        run = CollectConfig(
            suite=cfg.suite,
            episodes_per_task=cfg.demos_per_task,
            out=out / "demos",
            seed=graph.seeds["collect"],
            num_envs=cfg.compute.num_envs,
            benchmark=cfg.benchmark,
            workers=cfg.compute.workers,
        )
        options = {"suite": cfg.suite, "benchmark": cfg.benchmark, "seed": run.seed}
        options["num_envs"] = run.num_envs
        demos = graph.add(
            "collect",
            run.out,
            options={**options, "demos_per_task": cfg.demos_per_task},
            run=_collect("collect", run, "the scripted expert", graph.progress),
        )
    if "eval-expert" in cfg.evaluations:
        _evaluation(graph, "eval-expert", "expert", {}, inputs=(), settings={})
    return demos


@dataclass
class _Base:
    """The base policy as the later stages read it."""

    args: dict  # its factory's options, trained folders filled in
    inputs: list  # the folders among them
    settings: dict  # the rest, as the records compare them
    rollouts: Path
    rollout_args: dict = field(default_factory=dict)  # the rollout policy's reasoner options
    rollout_inputs: list = field(default_factory=list)


def _base(graph: _Graph, demos: Path) -> _Base:
    """``train-policy`` (the visuomotor BC) and ``collect-rollouts``, the base's own
    episodes; the rollout policy's stages where the base reads the camera."""
    cfg, out = graph.cfg, graph.out
    args = cfg.json_args("base_args")
    # a folder among the base's own options (a LeRobot policy's path) is an input, read
    # by content; its other options are settings
    folders = {k: Path(v).resolve() for k, v in args.items() if _is_folder(v)}
    settings = {
        "base_policy": cfg.base_policy,
        "base_args": {k: v for k, v in args.items() if k not in folders},
    }
    if cfg.base_policy == "visuomotor":
        run = TrainPolicyConfig(
            data=(demos,), out=out / "policy", steps=cfg.steps.policy, seed=cfg.seed
        )
        folders["path"] = graph.add(
            "train-policy",
            run.out,
            inputs=[("demos", demos)],
            options={"steps.policy": cfg.steps.policy, "seed": cfg.seed, **graph.threads},
            run=_train(
                "train-policy",
                lambda: train_policy(run, progress=graph.progress),
                lambda i: (
                    f"{i['seconds']:.0f} s, held-out action MSE {i['val_action_mse']:.4f} "
                    f"(mean action {i['val_action_mse_mean_baseline']:.4f})"
                ),
                run.out,
            ),
        )
    args = {**args, **{k: str(folder) for k, folder in folders.items()}}
    inputs = [(f"base_args.{k}", folder) for k, folder in folders.items()]
    rollouts = graph.collection(
        "collect-rollouts",
        out / "rollouts",
        cfg.base_policy,
        args,
        cfg.rollouts_per_task,
        {**settings, "rollouts_per_task": cfg.rollouts_per_task},
        cfg.base_policy,
        inputs=inputs,
    )
    base = _Base(args, inputs, settings, rollouts)
    planner = ReasonerPolicyArgs.from_dict(dict(graph.reasoner_args)).planner_name()
    if reads_frames(cfg.base_policy, args) and planner == "horizon":
        _rollout_policy(graph, base)
    return base


def _rollout_policy(graph: _Graph, base: _Base) -> None:
    """``train-rollout-policy``: neither world model renders the images a camera base
    reads, so inside them a state policy distilled from the base's rollouts acts in its
    place (horizon search only)."""
    cfg = graph.cfg
    run = TrainPolicyConfig(
        data=(base.rollouts,),
        out=graph.out / "rollout-policy",
        steps=cfg.steps.rollout_policy,
        seed=cfg.seed,
        policy=VisuomotorConfig(use_image=False, chunk_size=1),
    )

    def distil():
        try:
            return train_policy(run, progress=graph.progress)
        except ValueError as err:  # too few rollouts to hold any out
            raise ValueError(
                f"[train-rollout-policy] {err} (the base's rollouts in {base.rollouts}): "
                "raise rollouts_per_task, or run the paper preset (reasoner_args "
                '\'{"planner": "paper"}\')'
            ) from err

    graph.add(
        "train-rollout-policy",
        run.out,
        inputs=[("rollouts", base.rollouts)],
        options={
            "steps.rollout_policy": cfg.steps.rollout_policy,
            "seed": cfg.seed,
            **graph.threads,
        },
        run=_train(
            "train-rollout-policy",
            distil,
            lambda i: (
                "held-out error against the base's own actions "
                f"{i['val_action_mse']:.4f} (their mean {i['val_action_mse_mean_baseline']:.4f})"
            ),
            run.out,
        ),
    )
    base.rollout_args = {
        "rollout_policy": "visuomotor",
        "rollout_policy_args": {"path": str(run.out)},
    }
    base.rollout_inputs = [("rollout_policy_args.path", run.out)]


def _world_model_data(graph: _Graph, demos: Path, base: _Base) -> list:
    """The world model's datasets: the demonstrations, the base's rollouts, the rollout
    policy's own episodes (the states the look-ahead visits) and the scripted expert's
    across the success region's boundary."""
    cfg, out = graph.cfg, graph.out
    data = [("demos", demos), ("rollouts", base.rollouts)]
    if base.rollout_args and cfg.rollout_policy_episodes_per_task:
        count = cfg.rollout_policy_episodes_per_task
        folder = graph.collection(
            "collect-rollout-policy-episodes",
            out / "rollout-policy-episodes",
            "visuomotor",
            base.rollout_args["rollout_policy_args"],
            count,
            {"rollout_policy_episodes_per_task": count},
            "the rollout policy",
            inputs=base.rollout_inputs,
            render=False,
        )
        data.append(("rollout-policy-episodes", folder))
    if cfg.success_region_episodes_per_task:
        count, held = cfg.success_region_episodes_per_task, SuccessRegionConfig()
        folder = graph.collection(
            "collect-success-region",
            out / "success-region",
            "held-correction",
            held.policy_args(),
            count,
            {"region": dataclasses.asdict(held), "success_region_episodes_per_task": count},
            "the expert with held corrections past success",
            render=False,
            steps_after_success=held.steps_after_success,
        )
        data.append(("success-region", folder))
    return data


@dataclass
class _Learned:
    """The trained parts the reasoner columns read."""

    prior: Path
    value: Path
    world_model: Path


def _learned_parts(graph: _Graph, demos: Path, base: _Base, data: list) -> _Learned:
    """``fit-prior``, ``train-value``, ``train-world-model`` and, with the search's own
    episodes, ``collect-search-episodes`` and ``retrain-world-model``."""
    cfg, out, progress = graph.cfg, graph.out, graph.progress
    prior = FitPriorConfig(dataset=demos, out=out / "prior", prior=KDEPriorConfig(per_task=True))
    graph.add(
        "fit-prior",
        prior.out,
        inputs=[("demos", demos)],
        options={"per_task": True},
        run=_train(
            "fit-prior",
            lambda: fit_prior(prior),
            lambda i: f"{sum(i['num_points'])} actions, dim {i['dim']}",
            prior.out,
        ),
    )
    value = TrainValueConfig(
        data=demos,
        out=out / "value",
        rollouts=(base.rollouts,),
        steps=cfg.steps.value,
        seed=cfg.seed,
    )
    graph.add(
        "train-value",
        value.out,
        inputs=[("demos", demos), ("rollouts", base.rollouts)],
        options={"steps.value": cfg.steps.value, "seed": cfg.seed, **graph.threads},
        run=_train(
            "train-value",
            lambda: train_value(value, progress=progress),
            lambda i: (
                f"held-out Spearman {i['val_spearman']:.3f}; AUROC of the final states "
                f"of {i['rollouts']['episodes']} base-policy episodes "
                f"({i['rollouts']['successes']} successful) {i['rollouts']['auroc']:.3f}"
            ),
            value.out,
        ),
    )
    learned = _Learned(prior.out, value.out, _world_model(graph, "train-world-model", data))
    if cfg.search_episodes_per_task:
        args, inputs = _reasoner(graph, base, learned, learned.world_model)
        count = cfg.search_episodes_per_task
        searched = graph.collection(
            "collect-search-episodes",
            out / "search-episodes",
            "reasoner",
            args,
            count,
            {
                **base.settings,
                "reasoner_args": graph.reasoner_args,
                "search_episodes_per_task": count,
            },
            f"the reasoner on {learned.world_model}",
            inputs=inputs,
        )
        data = [*data, ("search-episodes", searched)]
        learned.world_model = _world_model(graph, "retrain-world-model", data)
    return learned


def _world_model(graph: _Graph, stage: str, data: list) -> Path:
    """A stage training the state world model on ``data``: ``train-world-model`` into
    ``world-model``, ``retrain-world-model`` (with the search's episodes) into
    ``world-model-retrained``."""
    cfg = graph.cfg
    folder = graph.out / (
        "world-model" if stage == "train-world-model" else "world-model-retrained"
    )
    run = TrainWorldModelConfig(
        data=tuple(f for _, f in data), out=folder, steps=cfg.steps.world_model, seed=cfg.seed
    )

    def train():
        info = train_world_model(run, progress=graph.progress)
        print(
            f"[{stage}] held-out 5-step MSE {info['val_mse_5']:.3g} (copy last "
            f"{info['val_mse_5_copy_last']:.3g}); {info['train_successes']} of "
            f"{info['train_success_labels']} training steps end in success -> {folder}"
        )
        for root, e in info.get("val_by_data", {}).items():
            print(
                f"[{stage}]   on {Path(root).name}: 5-step MSE {e['val_mse_5']:.3g} "
                f"(copy last {e['val_mse_5_copy_last']:.3g})"
            )
        warning = worse_than_copying(info, stage)
        if warning:
            print(f"vlar: warning: {warning}", file=sys.stderr)
        return info

    options = {"steps.world_model": cfg.steps.world_model, "seed": cfg.seed, **graph.threads}
    return graph.add(stage, folder, inputs=data, options=options, run=train)


def worse_than_copying(info: dict, stage: str) -> str | None:
    """A warning when the trained world model's held-out 5-step error on one of its
    datasets is above copying the last state, else ``None``. The search takes the best
    of k imagined branches, so such a model finds false successes there: on new tasks a
    model 20 times worse than copying on the base's rollouts broke 13 layouts and fixed
    2 (BENCHMARKS.md).

    Example:
        >>> line = worse_than_copying({"val_by_data": {"runs/r/rollouts": {"val_mse_5": 2e-3,
        ...     "val_mse_5_copy_last": 1e-3}}}, "train-world-model")
        >>> line.split(";")[0]  # doctest: +NORMALIZE_WHITESPACE
        "[train-world-model] the world model's held-out 5-step error is above copying the
        last state on rollouts (0.002 against 0.001)"
    """
    worse = [
        (Path(root).name, e["val_mse_5"], e["val_mse_5_copy_last"])
        for root, e in info.get("val_by_data", {}).items()
        if e["val_mse_5"] > e["val_mse_5_copy_last"]
    ]
    if not worse:
        return None
    where = ", ".join(f"{name} ({mse:.3g} against {copy:.3g})" for name, mse, copy in worse)
    return (
        f"[{stage}] the world model's held-out 5-step error is above copying the last "
        f"state on {where}; the learned column searches with it: give it more of that "
        "data or more steps (steps.world_model), and measure it where the search uses it "
        "with bench/world_model_kstep.py"
    )


def _reasoner(
    graph: _Graph, base: _Base, learned: _Learned, world_model: Path | None, oracle: bool = False
):
    """The reasoner's options (the run's ``reasoner_args`` over them) around ``base``
    with the learned value (the simulator's ``oracle`` reward instead) and ``world_model``
    (``None``: the simulator, its branches continued as the run's
    ``simulator_continuation`` says), and the folders among them."""
    args = {"prior": str(learned.prior), "base": base.settings["base_policy"]}
    args["base_args"] = base.args
    inputs = [("prior", learned.prior), *base.inputs]
    if world_model is None:
        extra = simulator_options(graph.cfg.simulator_continuation, base.rollout_args)
    else:
        extra = {**base.rollout_args, "world_model": str(world_model)}
    if "rollout_policy" in extra:
        inputs += base.rollout_inputs
    if world_model is not None:
        inputs.append(("world_model", world_model))
    if not oracle:
        inputs.append(("value", learned.value))
    value = "oracle" if oracle else str(learned.value)
    return {**args, **extra, "value": value, **graph.reasoner_args}, inputs


def _evaluations(graph: _Graph, base: _Base, learned: _Learned) -> None:
    """The base, and the reasoner around it on the simulator with the learned value, on
    the learned world model and value, and (if asked) on the simulator with the oracle."""
    cfg = graph.cfg
    reasoner = {
        **base.settings,
        "reasoner_args": graph.reasoner_args,
        "simulator_continuation": cfg.simulator_continuation,
    }
    columns = {
        "eval-base": (cfg.base_policy, (base.args, base.inputs), base.settings),
        "eval-reasoner": ("reasoner", _reasoner(graph, base, learned, None), reasoner),
        "eval-reasoner-learned": (
            "reasoner",
            _reasoner(graph, base, learned, learned.world_model),
            reasoner,
        ),
        "eval-reasoner-oracle": (
            "reasoner",
            _reasoner(graph, base, learned, None, oracle=True),
            reasoner,
        ),
    }
    for name, (policy, (args, inputs), settings) in columns.items():
        if name in cfg.evaluations:
            _evaluation(graph, name, policy, args, inputs, settings)


def _evaluation(graph: _Graph, name: str, policy: str, args: dict, inputs, settings) -> None:
    """An evaluation stage: it grows with more episodes on the run's evaluation layouts."""
    cfg, out = graph.cfg, graph.out
    options = {**graph.where, **settings, "policy": policy, "seed": graph.seeds["eval"]}
    options["num_envs"] = cfg.compute.num_envs
    graph.add(
        name,
        out / name,
        inputs=inputs,
        options={**options, "eval_episodes": cfg.eval_episodes},
        grows=("eval_episodes",),
        run=lambda: evaluate_column(
            cfg, out, name, policy, args, graph.seeds["eval"], graph.progress
        ),
    )
