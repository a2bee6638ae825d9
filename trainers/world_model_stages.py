"""The pipeline's world-model stages: train the state world model, keep one trained on
the same data, and DAgger's rounds of the search's own episodes.

``train-world-model`` trains the model on the demonstrations, the base's rollouts and
the rollout policy's episodes. With ``search_episodes_per_task`` that model is
``world-model-first``, and each of ``search_rounds`` rounds runs the reasoner on the
last model (``collect-search-episodes``, :mod:`vlar_torchrl.trainers.search_episodes`)
and trains the next on everything so far (``retrain-world-model``); the last is
``world-model``. With ``branch_roots_per_task``, the last model's own branches are
replayed in the simulator (``collect-branches``, on layouts from ``seed + 60000``) and
its success head is fine-tuned on them into ``world-model-tuned``
(``train-success-head``), the model the learned column searches with; with
``branch_rounds`` > 1, each later round replays the branches from where the reasoner
searching with the last tuned model still fails, and tunes again on all of them. A folder that
exists is kept only if it was trained on the same data (paths and episode counts), per
task or not as asked, with the same success weight.

Example:
    >>> from vlar_torchrl.trainers.world_model_stages import world_model_folders
    >>> [p.name for p in world_model_folders(Path("run"), rounds=2)]
    ['world-model-first', 'world-model-round-1', 'world-model']
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from vlar_torchrl.benchmarks import get_benchmark
from vlar_torchrl.data import dataset_episodes
from vlar_torchrl.world_models import StateEnsembleConfig

from .branch_replay import CollectBranchesConfig, collect_branches
from .search_episodes import collect_search_episodes
from .success_head import TrainSuccessHeadConfig, train_success_head
from .world_model import TrainWorldModelConfig, train_world_model

__all__ = [
    "check_trained_on",
    "committee_folders",
    "round_suffix",
    "train_stage_world_model",
    "train_world_models",
    "tune_success_head",
    "world_model_folders",
    "worse_than_copying",
]


def round_suffix(search_round: int) -> str:
    """What the stages and folders of round ``search_round`` (from 1) end with: nothing
    for the first (today's names), ``-round-r`` after it."""
    return "" if search_round == 1 else f"-round-{search_round}"


def committee_folders(out: Path, committee) -> list[str]:
    """The folders of ``world_model_committee`` (relative ones inside ``out``), each
    checked to hold a saved world model before any stage runs."""
    folders = [Path(p) if Path(p).is_absolute() else Path(out) / p for p in committee]
    missing = [str(f) for f in folders if not (f / "config.json").is_file()]
    if missing:
        raise FileNotFoundError(
            f"world_model_committee names {missing}, which hold no saved world model: give "
            "the folders of other runs' world models (relative to the run's folder, or "
            "absolute), e.g. a build moved aside as world-model-tuned-nohist"
        )
    return [str(f) for f in folders]


def world_model_folders(out: Path, rounds: int) -> list[Path]:
    """The models the search's rounds train, in order: ``world-model-first``, one per
    round but the last (``world-model-round-r``), and ``world-model``."""
    middle = [out / f"world-model-round-{r}" for r in range(1, rounds)]
    return [out / "world-model-first", *middle, out / "world-model"]


def check_trained_on(
    world_model: Path,
    data: tuple,
    per_task: bool = True,
    stage: str = "train-world-model",
    options: dict | None = None,
) -> None:
    """Refuse to reuse a world model trained on other data than this run would use (other
    paths, or fewer or more episodes of one of them than it holds now), task-blind where
    this run's is conditioned on the task (or the other way round), or with other training
    ``options`` (of :class:`TrainWorldModelConfig`: ``success_weight``, ``lr_schedule``,
    and ``model.NAME`` for its model's; a model saved before an option existed was
    trained at its default)."""
    saved = world_model / "train_world_model_config.json"
    if not saved.exists():
        return
    trained = json.loads(saved.read_text())
    used = [str(Path(p)) for p in trained.get("data", [])]
    # one folder named relative to the working directory or absolute is the same data
    if [Path(p).resolve() for p in used] != [Path(p).resolve() for p in data]:
        raise FileExistsError(
            f"[{stage}] {world_model} was trained on {used}, and this run's world "
            f"model trains on {[str(p) for p in data]}: move {world_model} aside (or delete "
            "it) to train it again, or rerun with the options that made it"
        )
    # models trained before the record existed are not checked
    counted = json.loads((world_model / "config.json").read_text()).get("metrics", {})
    for root, episodes in counted.get("episodes_by_data", {}).items():
        now = dataset_episodes(root)
        if now != episodes:
            raise FileExistsError(
                f"[{stage}] {world_model} was trained on {episodes} episodes of {root}, "
                f"which holds {now} now: move {world_model} aside (or delete it) to train "
                "it again"
            )
    defaults = TrainWorldModelConfig()
    for name, wanted in (options or {}).items():
        if name.startswith("model."):  # an option of the model's architecture
            field = name.removeprefix("model.")
            made = trained.get("model", {}).get(field, getattr(defaults.model, field))
        else:
            made = trained.get(name, getattr(defaults, name))
        # as JSON stores it (tuples are lists there)
        if json.loads(json.dumps(made)) != json.loads(json.dumps(wanted)):
            raise FileExistsError(
                f"[{stage}] {world_model} was trained with {name} {made}, and this run's "
                f"with {wanted}: move {world_model} aside (or delete it) to train it again"
            )
    # models trained before the option existed are task-blind
    if bool(trained.get("per_task", False)) != per_task:
        made, wanted = ("task-blind", "per task") if per_task else ("per task", "task-blind")
        raise FileExistsError(
            f"[{stage}] {world_model} was trained {made}, and this run's world "
            f"model is {wanted}: move {world_model} aside (or delete it) to train it again"
        )


def worse_than_copying(info: dict, stage: str) -> str | None:
    """A warning line when the trained world model's held-out 5-step error on one of its
    datasets is above copying the last state (``info``: what
    :func:`~vlar_torchrl.trainers.world_model.train_world_model` returns), else ``None``.
    The search takes the best of k imagined branches, so a model that predicts a
    dataset's states worse than standing still finds false successes there: on new
    tasks a model 20 times worse than copying on the base's rollouts broke 13 layouts
    and fixed 2 (BENCHMARKS.md section 6).

    Example:
        >>> line = worse_than_copying({"val_by_data": {"runs/r/rollouts": {"val_mse_5": 2e-3,
        ...     "val_mse_5_copy_last": 1e-3}}}, "train-world-model")
        >>> line.split(";")[0]  # doctest: +NORMALIZE_WHITESPACE
        "vlar: warning: [train-world-model] the world model's held-out 5-step error is
        above copying the last state on rollouts (0.002 against 0.001)"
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
        f"vlar: warning: [{stage}] the world model's held-out 5-step error is above "
        f"copying the last state on {where}; the learned column searches with it: give "
        "it more of that data or more steps (world_model_steps), and measure it where "
        "the search uses it with bench/world_model_kstep.py"
    )


#: the options a kept world model must have been trained with, as this run's (the
#: model's own as ``model.NAME``)
CHECKED_OPTIONS = (
    "success_weight",
    "lr_schedule",
    "model.success_head",
    "model.relative_positions",
    "model.history",
    "model.linear_skip",
)


def stage_config(cfg, folder: Path, data: tuple) -> TrainWorldModelConfig:
    """The training run the pipeline ``cfg`` asks for ``folder``: its steps, task
    conditioning, success weight, rate schedule and success head (a separate one reads
    the relative positions its benchmark declares, none where it declares none)."""
    separate = cfg.world_model_success_head == "separate"
    pairs = getattr(get_benchmark(cfg.benchmark), "relative_positions", ()) if separate else ()
    return TrainWorldModelConfig(
        data=data,
        out=folder,
        steps=cfg.world_model_steps,
        per_task=cfg.world_model_per_task,
        success_weight=cfg.world_model_success_weight,
        lr_schedule=cfg.world_model_lr_schedule,
        model=StateEnsembleConfig(
            success_head=cfg.world_model_success_head,
            relative_positions=tuple(pairs),
            history=cfg.world_model_history,
            linear_skip=cfg.world_model_linear_skip,
        ),
    )


def training_options(run: TrainWorldModelConfig) -> dict:
    """The :data:`CHECKED_OPTIONS` of ``run``, as its saved config holds them."""
    saved = run.to_json()
    return {
        name: saved["model"][name.removeprefix("model.")]
        if name.startswith("model.")
        else saved[name]
        for name in CHECKED_OPTIONS
    }


def train_stage_world_model(cfg, folder: Path, data: tuple, stage: str, progress: bool) -> None:
    """Train the state world model on ``data`` into ``folder``, or keep the one there (if
    it was trained on the same data, per task as this run asks)."""
    run = stage_config(cfg, folder, data)
    if (folder / "model.safetensors").exists():
        check_trained_on(folder, data, cfg.world_model_per_task, stage, training_options(run))
        print(f"[{stage}] {folder} exists, skipping")
        return
    info = train_world_model(run, progress=progress)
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
        print(warning, file=sys.stderr)


#: the layouts of the world model's replayed branches start at the run's seed plus this
BRANCHES_SEED_OFFSET = 60_000
#: layouts between two rounds' branch collections
BRANCH_ROUND_SEEDS = 1_000


def _kept(folder: Path, config_name: str, options: dict, stage: str, added=None) -> bool:
    """Whether ``folder`` is a finished run of ``options`` (skip it); a run with other
    options is refused, naming the folder. ``added``: options newer than some folders,
    with the value a folder that does not record them was made with."""
    saved = folder / config_name
    if not saved.exists():
        return False
    if {**(added or {}), **json.loads(saved.read_text())} != options:
        raise FileExistsError(
            f"[{stage}] {folder} was made with other options (another world model or "
            f"collection): move it aside (or delete it) to make it again"
        )
    print(f"[{stage}] {folder} exists, skipping")
    return True


def tune_success_head(cfg, out: Path, world_model: Path, reasoner_args: dict, progress) -> Path:
    """``collect-branches`` and ``train-success-head`` of the pipeline ``cfg`` on
    ``world_model``, for each of ``cfg.branch_rounds`` rounds; returns the last tuned
    model's folder.

    Round 1 replays the branches searched from the base's failed states; round ``r > 1``
    from the states where the reasoner itself, searching with round ``r - 1``'s tuned
    model, still fails (``roots_from="reasoner"``, on layouts of its own), as DAgger
    collects where the learner goes. Every round tunes ``world_model``'s head on all the
    rounds' branches so far."""
    branch_args = json.dumps({k: v for k, v in reasoner_args.items() if k != "world_model"})
    collected, searcher = [], world_model
    for r in range(1, cfg.branch_rounds + 1):
        suffix = round_suffix(r)
        branches = CollectBranchesConfig(
            world_model=searcher,
            reasoner_args=branch_args,
            suite=cfg.suite,
            episodes_per_task=cfg.branch_episodes_per_task,
            roots_from="base" if r == 1 else "reasoner",
            roots_per_task=cfg.branch_roots_per_task,
            max_steps=cfg.max_steps,
            seed=cfg.seed + BRANCHES_SEED_OFFSET + (r - 1) * BRANCH_ROUND_SEEDS,
            out=out / f"branches{suffix}",
        )
        stage = f"collect-branches{suffix}"
        if not _kept(
            branches.out,
            "collect_branches_config.json",
            branches.to_json(),
            stage,
            added={"roots_from": "base"},  # every collection before the option
        ):
            info = collect_branches(branches, progress=progress)
            print(
                f"[{stage}] {info['branches']} branches replayed: {info['real_successes']} "
                f"succeed, the model says {info['predicted_successes']} ({info['both']} "
                f"both) -> {branches.out}"
            )
        collected.append(branches.out)
        last = r == cfg.branch_rounds
        tuned = TrainSuccessHeadConfig(
            world_model=world_model,
            branches=tuple(collected),
            out=out / ("world-model-tuned" if last else f"world-model-tuned-round-{r}"),
        )
        stage = f"train-success-head{suffix}"
        if not _kept(tuned.out, "train_success_head_config.json", tuned.to_json(), stage):
            info = train_success_head(tuned, progress=progress)
            b, a = info["val_before"], info["val_after"]
            print(
                f"[{stage}] held-out branches: step BCE {b['bce']:.4f} -> {a['bce']:.4f}, "
                f"said to succeed {b['branches_said']} -> {a['branches_said']} of "
                f"{a['branches']} ({a['branches_real']} do) -> {tuned.out}"
            )
        searcher = tuned.out
    return searcher


def train_world_models(cfg, out: Path, data: tuple, reasoner_args: dict, progress: bool) -> Path:
    """The world model the learned column searches with: :func:`_train_world_models`'s,
    with its success head tuned on its own replayed branches where
    ``cfg.branch_roots_per_task`` asks for it."""
    world_model = _train_world_models(cfg, out, data, reasoner_args, progress)
    if not cfg.branch_roots_per_task:
        return world_model
    return tune_success_head(cfg, out, world_model, reasoner_args, progress)


def _train_world_models(cfg, out: Path, data: tuple, reasoner_args: dict, progress: bool) -> Path:
    """Train ``out/world-model`` on ``data`` and return its folder (``cfg``: the run's
    :class:`~vlar_torchrl.trainers.pipeline.PipelineConfig`, which imports this module);
    with ``cfg.search_episodes_per_task``, through
    ``cfg.search_rounds`` rounds of the reasoner's own episodes (``reasoner_args``: its
    options but the world model, which each round sets to the last model)."""
    if not cfg.search_episodes_per_task:
        world_model = world_model_folders(out, rounds=0)[-1]
        train_stage_world_model(cfg, world_model, data, "train-world-model", progress)
        return world_model
    models = world_model_folders(out, cfg.search_rounds)
    train_stage_world_model(cfg, models[0], data, "train-world-model", progress)
    for r in range(1, cfg.search_rounds + 1):
        suffix = round_suffix(r)
        searched = collect_search_episodes(
            cfg,
            {**reasoner_args, "world_model": str(models[r - 1])},
            out / f"search-episodes{suffix}",
            progress,
            search_round=r,
        )
        data = data + (searched,)
        train_stage_world_model(cfg, models[r], data, f"retrain-world-model{suffix}", progress)
    return models[-1]
