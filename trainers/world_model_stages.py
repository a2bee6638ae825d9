"""The pipeline's world-model stages: train the state world model, keep one trained on
the same data, and the round of the search's own episodes.

``train-world-model`` trains the model on the demonstrations, the base's rollouts, the
rollout policy's episodes and the success region's. With ``search_episodes_per_task``
that model is ``world-model-first``: the reasoner searches with it
(``collect-search-episodes``, :mod:`vlar_torchrl.trainers.search_episodes`) and the model
is trained again on everything so far (``retrain-world-model``) into ``world-model``. A
folder that exists is kept only if it was trained on the same data (paths and episode
counts), per task or not as asked, with the same training options.

Example:
    >>> from vlar_torchrl.trainers.world_model_stages import world_model_folders
    >>> [p.name for p in world_model_folders(Path("run"), search=True)]
    ['world-model-first', 'world-model']
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from vlar_torchrl.data import dataset_episodes

from .search_episodes import collect_search_episodes
from .world_model import TrainWorldModelConfig, train_world_model

__all__ = [
    "check_trained_on",
    "train_stage_world_model",
    "train_world_models",
    "world_model_folders",
    "worse_than_copying",
]


def world_model_folders(out: Path, search: bool) -> list[Path]:
    """The models the world-model stages train, in order: ``world-model`` alone, or
    ``world-model-first`` and ``world-model`` with the search's episodes (``search``)."""
    return [out / "world-model-first", out / "world-model"] if search else [out / "world-model"]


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


#: the options a kept world model must have been trained with, as this run's
CHECKED_OPTIONS = ("success_weight", "lr_schedule")


def stage_config(cfg, folder: Path, data: tuple) -> TrainWorldModelConfig:
    """The training run the pipeline ``cfg`` asks for ``folder``: its steps and task
    conditioning, every other option at its default."""
    return TrainWorldModelConfig(
        data=data, out=folder, steps=cfg.world_model_steps, per_task=cfg.world_model_per_task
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


def train_world_models(cfg, out: Path, data: tuple, reasoner_args: dict, progress: bool) -> Path:
    """Train ``out/world-model`` on ``data`` and return its folder (``cfg``: the run's
    :class:`~vlar_torchrl.trainers.pipeline.PipelineConfig`, which imports this module);
    with ``cfg.search_episodes_per_task``, through a round of the reasoner's own episodes
    (``reasoner_args``: its options but the world model, set to the first model)."""
    models = world_model_folders(out, search=bool(cfg.search_episodes_per_task))
    train_stage_world_model(cfg, models[0], data, "train-world-model", progress)
    if len(models) == 1:
        return models[0]
    searched = collect_search_episodes(
        cfg, {**reasoner_args, "world_model": str(models[0])}, out / "search-episodes", progress
    )
    train_stage_world_model(cfg, models[1], data + (searched,), "retrain-world-model", progress)
    return models[1]
