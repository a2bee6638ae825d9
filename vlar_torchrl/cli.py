"""The ``vlar`` command.

This module is the application layer: it is the only module of ``vlar_torchrl`` that
imports ``vlar_torchrl.trainers`` (the library itself never does).

Examples::

    vlar collect --suite mw-dev --episodes-per-task 50 --out data/mw-dev
    vlar eval --policy expert --suite mw-dev --episodes 20 --out runs/expert
    vlar eval --benchmark point-mass --policy expert --episodes 5 --out runs/pm
    vlar train prior --dataset data/mw-dev --prior.per-task --out runs/prior
    vlar train value --data data/mw-dev --out runs/value
    vlar eval --policy reasoner --policy-args '{"prior": "runs/prior"}' --out runs/reasoner
    vlar inspect runs/reasoner --episode reach-v3/0 --strip strip.png
    vlar run                      # the main job on its small default
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
from typing import Annotated, Any, Union

import tyro

__all__ = ["main"]

#: the commands whose config has a ``benchmark`` and a nested ``env`` config
_BENCHMARK_COMMANDS = ("eval", "collect")


def _benchmark_arg(argv: list[str]) -> str | None:
    """The value of ``--benchmark`` for ``vlar eval`` / ``vlar collect``, if given."""
    if not argv or argv[0] not in _BENCHMARK_COMMANDS:
        return None
    for i, arg in enumerate(argv):
        if arg == "--benchmark" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--benchmark="):
            return arg.partition("=")[2]
    return None


def _with_env_type(cls, env_type):
    """``cls`` with its ``env`` field typed as ``env_type``, so that tyro offers the
    benchmark's own env options (``--env.FIELD``)."""
    sub = dataclasses.make_dataclass(
        cls.__name__,
        [("env", env_type, dataclasses.field(default_factory=env_type))],
        bases=(cls,),
    )
    sub.__doc__, sub._env_retyped = cls.__doc__, True
    return sub


def _as_base(cfg):
    """A config of a class made by :func:`_with_env_type` as its (importable, picklable)
    base class, for the worker processes."""
    base = type(cfg).__mro__[1]
    return base(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)})


def _commands(benchmark: str | None = None):
    from vlar_torchrl.evaluation import EvalConfig
    from vlar_torchrl.evaluation.inspect_run import InspectConfig
    from vlar_torchrl.evaluation.report import ReportConfig
    from vlar_torchrl.trainers.collect import CollectConfig
    from vlar_torchrl.trainers.lerobot_policy import TrainLeRobotConfig
    from vlar_torchrl.trainers.pipeline import PipelineConfig
    from vlar_torchrl.trainers.policy import TrainPolicyConfig
    from vlar_torchrl.trainers.prior import FitPriorConfig
    from vlar_torchrl.trainers.value import TrainValueConfig
    from vlar_torchrl.trainers.world_model import TrainWorldModelConfig

    train = Union[  # noqa: UP007  (tyro reads the Union of subcommands)
        Annotated[TrainValueConfig, tyro.conf.subcommand("value")],
        Annotated[TrainWorldModelConfig, tyro.conf.subcommand("world-model")],
        Annotated[FitPriorConfig, tyro.conf.subcommand("prior")],
        Annotated[TrainPolicyConfig, tyro.conf.subcommand("policy")],
        Annotated[TrainLeRobotConfig, tyro.conf.subcommand("lerobot")],
    ]
    if benchmark is not None:  # another benchmark's env options
        from vlar_torchrl.benchmarks import get_benchmark
        from vlar_torchrl.envs import MetaWorldConfig

        env_type = get_benchmark(benchmark).config_type
        if env_type is not MetaWorldConfig:
            CollectConfig = _with_env_type(CollectConfig, env_type)  # noqa: N806
            EvalConfig = _with_env_type(EvalConfig, env_type)  # noqa: N806
    return {
        "collect": CollectConfig,
        "train": train,
        "eval": EvalConfig,
        "inspect": InspectConfig,
        "report": ReportConfig,
        "run": PipelineConfig,
    }


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM while starting up: nothing ran yet
        print("vlar: interrupted", file=sys.stderr)
        return 130


def _main(argv: list[str] | None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    torch.set_num_threads(int(os.environ.get("VLAR_NUM_THREADS", "1")))
    signal.signal(signal.SIGTERM, _interrupt)  # `kill` stops a run as Ctrl-C does
    args = sys.argv[1:] if argv is None else list(argv)
    benchmark = _benchmark_arg(args)
    try:
        commands = _commands(benchmark)
    except (ValueError, TypeError) as err:  # an unknown --benchmark
        print(f"vlar: error: {err}", file=sys.stderr)
        return 2
    # tyro.extras.subcommand_cli_from_dict, with a description of our own for each command:
    # it would describe `train` (a Union of subcommands) by typing.Union's docstring
    described = {"train": "Train a part: the value, a world model, a policy, the prior."}
    choices = [
        Annotated[Any, tyro.conf.subcommand(n, constructor=c, description=described.get(n))]
        for n, c in commands.items()
    ]
    cfg = tyro.cli(
        Union[tuple(choices)],  # noqa: UP007  (a Union built from a tuple)
        args=args,
        prog="vlar",
        description="VLA-Reasoner on TorchRL: collect, fit the prior, evaluate, run the pipeline.",
    )
    if getattr(type(cfg), "_env_retyped", False):
        cfg = _as_base(cfg)
    try:
        return _run(cfg)
    except (ValueError, FileExistsError, FileNotFoundError, KeyError) as err:
        print(f"vlar: error: {err}", file=sys.stderr)
        return 2
    except (PermissionError, NotADirectoryError, IsADirectoryError) as err:  # a folder in the way
        print(
            f"vlar: error: cannot write {err.filename} ({err.strerror}); choose a folder you "
            "can write to (--out), or fix its permissions",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:  # Ctrl-C, or the SIGTERM below: what finished is kept
        print("vlar: interrupted; run the same command again to continue", file=sys.stderr)
        return 130
    return 0


def _collected(info: dict, cfg) -> None:
    print(
        f"collected {info['episodes']} episodes, {info['frames']} frames in "
        f"{info['seconds']:.1f} s ({info['frames_per_second']:.0f} frames/s) -> {info['out']}"
    )
    print(json.dumps(info["tasks"], indent=1))


def _fitted_prior(info: dict, cfg) -> None:
    print(
        f"fitted a KDE prior of dim {info['dim']} on {sum(info['num_points'])} actions "
        f"({len(info['num_points'])} KDE(s)) in {info['seconds']:.1f} s -> {info['out']}"
    )


def _trained_value(info: dict, cfg) -> None:
    print(
        f"trained a {cfg.value.input} progress value in {info['seconds']:.1f} s: held-out "
        f"MSE {info['val_mse']:.4f}, Spearman {info['val_spearman']:.3f} "
        f"({info['val_episodes']} episodes) -> {info['out']}"
    )
    if "rollouts" in info:
        r = info["rollouts"]
        print(
            f"final states of {r['episodes']} rollouts ({r['successes']} successful): AUROC "
            f"{r['auroc']:.3f}, mean value {r['mean_value_success']:.3f} (successes) vs "
            f"{r['mean_value_failure']:.3f} (failures)"
        )
        at = ", ".join(f"{k} {v:.3f}" for k, v in r["auroc_at"].items())
        print(f"AUROC of the final outcome from the state at {at} of each episode")


def _trained_world_model(info: dict, cfg) -> None:
    print(
        f"trained a state world model in {info['seconds']:.1f} s: held-out MSE "
        f"1 step {info['val_mse_1']:.3g} (copy last {info['val_mse_1_copy_last']:.3g}), "
        f"5 steps {info['val_mse_5']:.3g} (copy last {info['val_mse_5_copy_last']:.3g})"
        f" -> {info['out']}"
    )
    for root, e in info.get("val_by_data", {}).items():
        print(
            f"  held-out episodes of {root}: 1 step {e['val_mse_1']:.3g} (copy last "
            f"{e['val_mse_1_copy_last']:.3g}), 5 steps {e['val_mse_5']:.3g} (copy last "
            f"{e['val_mse_5_copy_last']:.3g})"
        )


def _trained_lerobot(info: dict, cfg) -> None:
    loss = "n/a" if info["last_loss"] is None else f"{info['last_loss']:.4g}"
    print(
        f"trained a LeRobot {cfg.policy} policy with LeRobot's trainer: {info['steps']} "
        f"steps ({info['steps'] - info['resumed_from']} in this run, "
        f"{info['seconds']:.1f} s), last logged loss {loss}, "
        f"{info['model_bytes'] / 2**20:.1f} MiB -> {info['pretrained_model']}"
    )


def _trained_policy(info: dict, cfg) -> None:
    print(
        f"trained a visuomotor policy in {info['seconds']:.1f} s: held-out action MSE "
        f"{info['val_action_mse']:.4f} (mean action {info['val_action_mse_mean_baseline']:.4f}),"
        f" chunk MSE {info['val_chunk_mse']:.4f} -> {info['out']}"
    )


def _evaluated(result: dict, cfg) -> None:
    from vlar_torchrl.evaluation import format_table

    print(format_table(result))
    print(f"results: {cfg.out}/results.json  episodes: {cfg.out}/eval.mcap")


def _inspected(summary: dict, cfg) -> int:
    from vlar_torchrl.evaluation.inspect_run import format_inspect

    print(format_inspect(summary))
    if summary["strip"] is not None:
        print(f"strip: {summary['strip']}")
    if summary["damage"] is not None and not cfg.allow_damaged:
        print(
            f"vlar: error: {summary['warning']}; the numbers above stop at the damage (pass "
            "--allow-damaged to accept them with exit status 0)",
            file=sys.stderr,
        )
        return 3
    return 0


def _reported(info: dict, cfg) -> None:
    print(info["table"])
    print(f"report: {info['report']} ({len(info['files'])} files in {info['out']})")


def _run(cfg) -> int:
    """Run the command ``cfg`` configures and print what it made; its exit status."""
    from vlar_torchrl.evaluation import EvalConfig, evaluate
    from vlar_torchrl.evaluation.inspect_run import InspectConfig, run_inspect
    from vlar_torchrl.evaluation.report import ReportConfig, write_report
    from vlar_torchrl.trainers.collect import CollectConfig, collect
    from vlar_torchrl.trainers.lerobot_policy import TrainLeRobotConfig, train_lerobot
    from vlar_torchrl.trainers.pipeline import PipelineConfig, run_pipeline
    from vlar_torchrl.trainers.policy import TrainPolicyConfig, train_policy
    from vlar_torchrl.trainers.prior import FitPriorConfig, fit_prior
    from vlar_torchrl.trainers.value import TrainValueConfig, train_value
    from vlar_torchrl.trainers.world_model import TrainWorldModelConfig, train_world_model

    # each command's config -> (what runs it, what prints its result and gives the status)
    commands = {
        CollectConfig: (collect, _collected),
        FitPriorConfig: (fit_prior, _fitted_prior),
        TrainValueConfig: (train_value, _trained_value),
        TrainWorldModelConfig: (train_world_model, _trained_world_model),
        TrainLeRobotConfig: (train_lerobot, _trained_lerobot),
        TrainPolicyConfig: (train_policy, _trained_policy),
        EvalConfig: (evaluate, _evaluated),
        InspectConfig: (run_inspect, _inspected),
        ReportConfig: (write_report, _reported),
        PipelineConfig: (run_pipeline, None),
    }
    for config, (run, show) in commands.items():
        if isinstance(cfg, config):
            info = run(cfg)
            return (show(info, cfg) if show is not None else None) or 0
    raise TypeError(f"no command runs a {type(cfg).__name__}")


if __name__ == "__main__":
    sys.exit(main())
