"""Episodes of a benchmark's tasks (Meta-World by default), written as a LeRobot dataset (v3).

The tasks, envs, instructions, scripted experts and control rate come from the
collection's benchmark (``CollectConfig.benchmark``, see :mod:`vlar_torchrl.benchmarks`).
By default these are the scripted expert's demonstrations, on chosen layouts (seeds
``seed, seed + 1, ...``). With ``policy`` set to any registered policy (the learned base
policy, say), episodes are gathered with a TorchRL ``Collector`` that resets each env
to a new layout drawn from its seeded generator, and ``keep="failures"`` keeps only the
episodes the policy failed: the world model's extra training data (sec. 4.1).

Each task's episodes are collected into a LeRobot dataset of their own in a staging folder
``<out>.partial/`` and finalized there; when every task is done, LeRobot's
``aggregate_datasets`` merges them (and, with ``append``, the existing dataset) into
``out``. A collection that is interrupted keeps every finished task: running the same
command again collects only the missing ones.

Frames follow LeRobot's conventions: ``observation.image`` (H, W, 3), ``observation.state``
(the benchmark's ``state_dim``: 39 for Meta-World; with ``--env.agent-pos``, LeRobot's
Meta-World convention, the 4-D ``agent_pos``, and the 39-D state as ``vlar.state``),
``action`` (4 for Meta-World),
``next.reward``, ``next.success``, ``next.done``, the per-frame
``task`` string (the language instruction), and ``episode_seed`` (the layout).

Examples:
    >>> import tempfile
    >>> from vlar_torchrl.trainers.collect import CollectConfig, collect
    >>> out = tempfile.mkdtemp() + "/demos"
    >>> info = collect(CollectConfig(suite="reach", episodes_per_task=2, out=out), progress=False)
    >>> info["episodes"]
    2
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch
from tqdm.auto import tqdm
from vlar_torchrl.envs import MetaWorldConfig  # the default benchmark's env config

from vlar_torchrl.benchmarks import (
    DEFAULT_BENCHMARK,
    Benchmark,
    env_config_for,
    get_benchmark,
    policy_factory,
)
from vlar_torchrl.checks import check_writable_folder
from vlar_torchrl.evaluation.episodes import run_episodes
from vlar_torchrl.evaluation.runner import policy_env_config
from vlar_torchrl.policies.registry import (
    check_policy_args,
    parse_json_object,
)
from vlar_torchrl.policies.serving import check_policy_tasks

from .collect_features import FULL_STATE, dataset_features, existing_seed_start
from .collect_workers import collect_tasks

__all__ = ["FULL_STATE", "CollectConfig", "collect", "dataset_features", "split_by_outcome"]


FPS = 80  # Meta-World's control rate; a dataset gets its benchmark's ``fps``
KEEP = ("successes", "failures", "all")


def _wanted(success: bool, keep: str) -> bool:
    return keep == "all" or (keep == "successes") == success


@dataclass
class CollectConfig:
    """A demonstration collection.

    Attributes:
        suite: a suite, a task, or a comma-separated list.
        episodes_per_task: successful demonstrations to keep per task.
        out: the dataset folder (must not exist unless ``append``).
        seed: episode seeds of a task start here (after the existing ones with ``append``).
        action_noise: standard deviation of Gaussian noise on the expert's actions.
        policy: ``"expert"`` (the benchmark's scripted expert on seeded layouts), or a
            registered policy name or ``module:factory``, run through a TorchRL
            ``Collector``.
        policy_args: the policy factory's options, a JSON object string.
        keep: which episodes to keep: ``"successes"``, ``"failures"`` or ``"all"``.
        max_attempts: at most this many episodes per kept episode are tried.
        video: store images as video (AV1 via LeRobot) instead of PNG frames.
        append: add episodes to an existing dataset with the same features.
        num_envs: environments stepped together.
        repo_id: the LeRobot ``repo_id`` written in the dataset's metadata.
        benchmark: the benchmark (``metaworld``, ``point-mass``, a registered name or an
            import path), see :mod:`vlar_torchrl.benchmarks`; the saved configuration
            names it only when it is not ``metaworld``.
        env: environment options (the benchmark's env config); demonstrations end
            ``steps_after_success`` steps after the first success.
        workers: processes collecting tasks side by side (each task's seeds and dataset
            are its own, so the episodes are the same for any number; only the wall time
            changes, see :mod:`vlar_torchrl.trainers.collect_workers`). A benchmark
            registered at run time must be registered where the workers import it, as
            for ``vlar eval --backend process``.
    """

    suite: str = "mw-dev"
    episodes_per_task: int = 50
    out: Path = Path("data/mw-dev-demos")
    seed: int = 0
    action_noise: float = 0.0
    policy: str = "expert"
    policy_args: str = "{}"
    keep: Literal["successes", "failures", "all"] = "successes"
    max_attempts: int = 3
    video: bool = False
    append: bool = False
    num_envs: int = 4
    repo_id: str = "vlar/metaworld-demos"  # another benchmark's: vlar/<name>-demos
    benchmark: str = DEFAULT_BENCHMARK
    env: MetaWorldConfig = field(default_factory=lambda: _default_env())
    workers: int = 1

    def __post_init__(self) -> None:
        try:
            bench = get_benchmark(self.benchmark)
        except (ValueError, TypeError):  # validate() says why
            return
        self.env = env_config_for(bench, self.env, _default_env())
        if self.suite == _DEFAULT_SUITE and _DEFAULT_SUITE not in bench.suites():
            self.suite = bench.default_suite
        if self.repo_id == _DEFAULT_REPO_ID and bench.name != DEFAULT_BENCHMARK:
            self.repo_id = f"vlar/{bench.name}-demos"

    def get_benchmark(self) -> Benchmark:
        return get_benchmark(self.benchmark)

    def validate(self) -> None:
        bench = self.get_benchmark()
        if not isinstance(self.env, bench.config_type):
            raise ValueError(
                f"env must be a {bench.config_type.__name__} for benchmark {bench.name!r}, "
                f"got {type(self.env).__name__}"
            )
        tasks = bench.resolve_tasks(self.suite)
        self.env.validate()
        if not getattr(self.env, "terminate_on_success", True):
            raise ValueError("demonstrations are cut after success: keep terminate_on_success")
        if self.episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be >= 1, got {self.episodes_per_task}")
        if self.max_attempts < 1 or self.num_envs < 1 or self.workers < 1:
            raise ValueError("max_attempts, num_envs and workers must be >= 1")
        if self.keep not in KEEP:
            raise ValueError(f"keep must be one of {KEEP}, got {self.keep!r}")
        if self.policy != "expert":
            factory = policy_factory(bench, self.policy)
            check_policy_args(factory, self.policy_kwargs(), self.policy)
            instructions = {t: bench.instruction_for(t) for t in tasks}
            check_policy_tasks(factory, self.policy_kwargs(), instructions)
            if self.action_noise:
                raise ValueError("action_noise applies to the scripted expert only")
        elif bench.expert(tasks[0]) is None:
            raise ValueError(
                f"benchmark {bench.name!r} has no scripted expert: collect with --policy"
            )
        self.policy_kwargs()
        check_writable_folder(self.out, "--out")

    def policy_kwargs(self) -> dict:
        return parse_json_object(self.policy_args, "policy_args")

    def to_json(self) -> dict:
        data = dataclasses.asdict(self)
        data["out"] = str(self.out)
        del data["workers"]  # not what is collected: a resume may use another number
        if data["benchmark"] == DEFAULT_BENCHMARK:  # as before benchmarks: resumes unchanged
            del data["benchmark"]
        return data


_DEFAULT_SUITE = "mw-dev"
_DEFAULT_REPO_ID = "vlar/metaworld-demos"


def _default_env() -> MetaWorldConfig:
    return MetaWorldConfig(max_steps=500, steps_after_success=5)


def _stage_task(task: str, cfg: CollectConfig, root: Path, seed_start: int, bar) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    bench = cfg.get_benchmark()
    dataset = LeRobotDataset.create(
        cfg.repo_id,
        bench.fps,
        dataset_features(cfg.env, cfg.video, bench),
        root=root,
        use_videos=cfg.video,
    )
    policy = bench.expert(task, noise_std=cfg.action_noise, seed=cfg.seed)
    kept, tried, frames = 0, 0, 0
    budget = cfg.max_attempts * cfg.episodes_per_task
    env = None
    while kept < cfg.episodes_per_task and tried < budget:
        n = min(cfg.num_envs, cfg.episodes_per_task - kept, budget - tried)
        if env is None or env.batch_size[0] != n:
            if env is not None:
                env.close()
            env = bench.make_batched_env(task, n, cfg.env)
        seeds = list(range(seed_start + tried, seed_start + tried + n))
        tried += n
        for traj in run_episodes(env, policy, seeds, cfg.env.max_steps):
            success = bool(traj.get(("next", "success")).any())
            if not _wanted(success, cfg.keep) or kept >= cfg.episodes_per_task:
                continue
            frames += _add_episode(dataset, traj, bench.instruction_for(task))
            kept += 1
            bar.update(1)
    if env is not None:
        env.close()
    dataset.finalize()
    if kept < cfg.episodes_per_task:
        bar.write(
            f"{task}: only {kept} of {cfg.episodes_per_task} episodes were {cfg.keep} in "
            f"{tried} tries; raise --max-attempts or lower --action-noise"
        )
    return {"task": task, "episodes": kept, "tried": tried, "frames": frames}


def _stage_task_collected(task: str, cfg: CollectConfig, root: Path, seed: int, bar) -> dict:
    """A task's episodes of ``cfg.policy``, gathered with a TorchRL ``Collector``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from torchrl.collectors import Collector

    bench = cfg.get_benchmark()
    factory = policy_factory(bench, cfg.policy)
    env_cfg = policy_env_config(cfg.env, factory, cfg.policy_kwargs())
    dataset = LeRobotDataset.create(
        cfg.repo_id,
        bench.fps,
        dataset_features(cfg.env, cfg.video, bench),
        root=root,
        use_videos=cfg.video,
    )
    env = bench.make_batched_env(task, cfg.num_envs, env_cfg)
    env.set_seed(seed)  # the layouts: each env draws its episode seeds from this
    policy = factory(task, env, **cfg.policy_kwargs())
    collector = Collector(
        env,
        policy,
        frames_per_batch=cfg.num_envs * min(100, cfg.env.max_steps),
        total_frames=-1,
    )
    kept = tried = frames = successes = 0
    budget = cfg.max_attempts * cfg.episodes_per_task
    pending: list[list] = [[] for _ in range(cfg.num_envs)]  # each env's unfinished episode
    try:
        for batch in collector:
            done = batch.get(("next", "done")).reshape(cfg.num_envs, -1)
            for i in range(cfg.num_envs):
                ends = (done[i].nonzero().reshape(-1) + 1).tolist()
                start = 0
                for end in ends:
                    pieces = pending[i] + [batch[i, start:end]]
                    pending[i], start = [], end
                    traj = torch.cat(pieces) if len(pieces) > 1 else pieces[0]
                    tried += 1
                    success = bool(traj.get(("next", "success")).any())
                    successes += success
                    if _wanted(success, cfg.keep) and kept < cfg.episodes_per_task:
                        frames += _add_episode(dataset, traj, bench.instruction_for(task))
                        kept += 1
                        bar.update(1)
                if start < done.shape[1]:
                    pending[i].append(batch[i, start:])
            if kept >= cfg.episodes_per_task or tried >= budget:
                break
    finally:
        collector.shutdown()
    dataset.finalize()
    if kept < cfg.episodes_per_task:
        bar.write(
            f"{task}: only {kept} of {cfg.episodes_per_task} episodes were {cfg.keep} in "
            f"{tried} tries; raise --max-attempts"
        )
    return {
        "task": task,
        "episodes": kept,
        "tried": tried,
        "frames": frames,
        "success_rate": successes / tried if tried else float("nan"),
    }


def _add_episode(dataset, traj, instruction: str) -> int:
    states = traj.get(("observation", "state")).numpy()
    full_states = None
    if FULL_STATE in dataset.features:  # LeRobot's convention: agent_pos is the state
        full_states, states = states, traj.get(("observation", "agent_pos")).numpy()
    actions = traj.get("action").numpy()
    rewards = traj.get(("next", "reward")).numpy()
    successes = traj.get(("next", "success")).numpy()
    dones = traj.get(("next", "done")).numpy()
    seeds = traj.get("episode_seed").numpy()
    images = traj.get(("observation", "image"), None)
    images = None if images is None else images.permute(0, 2, 3, 1).numpy()
    for t in range(traj.shape[0]):
        frame = {
            "observation.state": states[t],
            "action": actions[t],
            "next.reward": rewards[t],
            "next.success": successes[t],
            "next.done": dones[t],
            "episode_seed": seeds[t],
            "task": instruction,
        }
        if images is not None:
            frame["observation.image"] = images[t]
        if full_states is not None:
            frame[FULL_STATE] = full_states[t]
        dataset.add_frame(frame)
    dataset.save_episode()
    return traj.shape[0]


def collect(cfg: CollectConfig, *, progress: bool = True) -> dict:
    """Collect (or resume, or append) demonstrations; returns counts and frames per second."""
    import datasets
    from lerobot.datasets.aggregate import aggregate_datasets

    datasets.disable_progress_bars()  # one bar per saved episode would bury ours
    cfg.validate()
    tasks = cfg.get_benchmark().resolve_tasks(cfg.suite)
    out = Path(cfg.out)
    if out.exists() and not cfg.append:
        raise FileExistsError(
            f"{out} already exists; pass --append to add episodes to it, or choose another --out"
        )
    seed_start = existing_seed_start(out, cfg) if out.exists() else cfg.seed
    staging = out.with_name(out.name + ".partial")
    config_file = staging / "collect_config.json"
    if staging.exists():
        saved = json.loads(config_file.read_text()) if config_file.exists() else None
        if saved != cfg.to_json():
            raise FileExistsError(
                f"{staging} holds an interrupted collection with other options; re-run it "
                "with the same options to finish it, or delete the folder"
            )
    staging.mkdir(parents=True, exist_ok=True)
    config_file.write_text(json.dumps(cfg.to_json(), indent=2))

    bar = tqdm(
        total=len(tasks) * cfg.episodes_per_task, desc="collect", unit="ep", disable=not progress
    )
    done, jobs, t0 = {}, [], time.perf_counter()
    for task in tasks:
        part, marker = staging / task, staging / f"{task}.done.json"
        if marker.exists():
            done[task] = json.loads(marker.read_text())
            bar.update(done[task]["episodes"])
            continue
        if part.exists():
            shutil.rmtree(part)  # an unfinished task from an interrupted run
        if cfg.policy == "expert":
            jobs.append((_stage_task, task, part, seed_start))
        else:
            jobs.append(
                (_stage_task_collected, task, part, seed_start + 1_000_003 * tasks.index(task))
            )
    for task, counts in collect_tasks(jobs, cfg, bar, workers=cfg.workers):
        done[task] = counts
        (staging / f"{task}.done.json").write_text(json.dumps(counts))
    stats = [done[task] for task in tasks]  # merged in the suite's order, whatever finished first
    bar.close()
    seconds = time.perf_counter() - t0

    roots = [staging / s["task"] for s in stats if s["episodes"] > 0]
    if out.exists():
        roots.insert(0, out)
    if not roots:
        raise RuntimeError("no episode was kept: every expert rollout failed")
    merged = out.with_name(out.name + ".merged")
    if merged.exists():
        shutil.rmtree(merged)
    aggregate_datasets(
        repo_ids=[cfg.repo_id] * len(roots), aggr_repo_id=cfg.repo_id, roots=roots, aggr_root=merged
    )
    runs = merged / "vlar"
    if out.exists() and (out / "vlar").exists():
        shutil.copytree(out / "vlar", runs)
    runs.mkdir(exist_ok=True)
    (runs / f"collect-{len(list(runs.glob('collect-*.json'))):03d}.json").write_text(
        json.dumps({"config": cfg.to_json(), "tasks": stats}, indent=2)
    )
    if out.exists():
        shutil.rmtree(out)
    merged.rename(out)
    shutil.rmtree(staging)
    new_frames = sum(s["frames"] for s in stats)
    tried = sum(s["tried"] for s in stats)
    rated = all("success_rate" in s for s in stats)  # a policy's episodes, not the expert's
    return {
        "episodes": sum(s["episodes"] for s in stats),
        # the share of the episodes tried that succeeded, over every task
        "success_rate": (
            sum(s["success_rate"] * s["tried"] for s in stats) / max(1, tried) if rated else None
        ),
        "frames": new_frames,
        "seconds": seconds,
        "frames_per_second": new_frames / seconds if seconds else float("nan"),
        "tasks": stats,
        "out": str(out),
    }


def split_by_outcome(root: str | Path, out: str | Path) -> dict:
    """Split a dataset of a policy's episodes into ``out/failures`` and ``out/successes``
    (an episode succeeded when ``next.success`` is set at any frame), with LeRobot's
    ``split_dataset``. A split with no episode is not written. Returns the episode
    indices of each split."""
    from lerobot.datasets.dataset_tools import split_dataset

    from vlar_torchrl.data import open_dataset, read_columns

    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} already exists; choose another folder or delete it")
    cols = read_columns(root, ["next.success"])
    episode = cols["episode_index"]
    won = set(episode[cols["next.success"].reshape(-1) > 0.5].tolist())
    splits = {
        "failures": sorted(set(episode.tolist()) - won),
        "successes": sorted(won),
    }
    splits = {k: v for k, v in splits.items() if v}
    staging = out.with_name(out.name + ".partial")
    if staging.exists():
        shutil.rmtree(staging)
    split_dataset(open_dataset(root), splits, output_dir=staging)
    staging.rename(out)
    return splits
