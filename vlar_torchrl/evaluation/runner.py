"""The evaluation runner: any TensorDict policy, on batched Meta-World envs, logged to MCAP.

Episode ``e`` of every task runs the layout of episode seed ``seed + e``, so layouts do not
depend on how episodes are batched (a neural policy's batched forward pass may still differ
in the last float bits between batch sizes; backends and worker counts run the same
batches). A run writes into its output folder:

* ``config.json`` - the resolved :class:`EvalConfig`;
* ``eval.mcap`` - every episode (camera, state, action, reward, success per step, and a
  summary per episode), see :mod:`vlar_torchrl.evaluation.mcap_log`;
* ``results.json`` - success per task and overall with 95% Wilson intervals, mean episode
  length and steps per second.

Running the same command again on the same folder continues where it stopped: finished
episodes are read back from ``eval.mcap`` and never run or counted twice. The same command
with more ``episodes`` extends a finished run with the next layouts.

Examples:
    >>> import tempfile
    >>> from vlar_torchrl.evaluation import EvalConfig, evaluate
    >>> cfg = EvalConfig(suite="reach", episodes=2, num_envs=2, out=tempfile.mkdtemp() + "/run")
    >>> result = evaluate(cfg, progress=False)
    >>> result["overall"]["episodes"], result["overall"]["success_rate"]
    (2, 1.0)
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from tqdm.auto import tqdm

from vlar_torchrl.envs import MetaWorldConfig, resolve_tasks
from vlar_torchrl.policies import load_policy_factory
from vlar_torchrl.policies.registry import parse_json_object

from .backends import BACKENDS, EpisodeJob, EpisodeOutcome, make_backend, run_jobs
from .mcap_log import EpisodeLogWriter, read_episodes
from .policy_env import policy_env_config
from .stats import wilson_interval
from .tables import text_table

__all__ = ["EvalConfig", "evaluate", "format_table", "policy_env_config", "summarise"]


@dataclass
class EvalConfig:
    """What to evaluate, on what, and where to write it.

    Attributes:
        policy: a registered policy name (``expert``) or an import path ``module:factory``
            of a factory ``factory(task, env, **policy_args) -> TensorDict policy``.
        policy_args: keyword arguments of the factory, as a JSON object string.
        suite: a suite (``mw-dev``, ``mt50``, ``easy``...), a task, or a comma-separated list.
        episodes: episodes per task.
        seed: episode ``e`` of a task runs the layout of episode seed ``seed + e``.
        num_envs: environments stepped together (one batch) per task.
        parallel: step them in worker processes (``ParallelEnv``) instead of in-process.
        backend: where episodes run: ``serial`` (this process), ``process`` (``workers``
            worker processes, each with its envs and policy) or ``ray`` (Ray tasks, on a
            local Ray instance or the cluster at ``ray_address``). Results are the same
            whatever the backend and worker count; a run may be resumed on another one.
        workers: worker processes (``process``) or concurrent Ray tasks (``ray``).
        ray_address: a Ray cluster to join (``auto``, ``ray://host:10001``); ``None``
            starts a local Ray instance with ``workers`` CPUs.
        log_images: write camera frames to the MCAP file.
        out: output folder.
        env: environment options.
    """

    policy: str = "expert"
    policy_args: str = "{}"
    suite: str = "mw-dev"
    episodes: int = 20
    seed: int = 0
    num_envs: int = 4
    parallel: bool = False
    backend: Literal["serial", "process", "ray"] = "serial"
    workers: int = 2
    ray_address: str | None = None
    log_images: bool = True
    out: Path = Path("runs/eval")
    env: MetaWorldConfig = field(default_factory=MetaWorldConfig)

    def validate(self) -> None:
        resolve_tasks(self.suite)
        self.env.validate()
        load_policy_factory(self.policy)
        self.policy_kwargs()
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs}")
        if self.backend not in BACKENDS:
            raise ValueError(
                f"unknown backend {self.backend!r}: choose one of {', '.join(BACKENDS)}"
            )
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")

    def policy_kwargs(self) -> dict:
        return parse_json_object(self.policy_args, "policy_args")

    def to_json(self) -> dict:
        data = dataclasses.asdict(self)
        data["out"] = str(self.out)
        return data


_PLACEMENT = ("out", "backend", "workers", "ray_address", "parallel")


def _check_out_dir(cfg: EvalConfig) -> bool:
    """Create the output folder, or accept it for resuming; True when resuming."""
    out = Path(cfg.out)
    config_path = out / "config.json"
    if config_path.exists():
        saved = json.loads(config_path.read_text())
        mine = cfg.to_json()
        for where in _PLACEMENT:  # where episodes run does not change their results
            saved.pop(where, None), mine.pop(where, None)
        # more episodes per task extend a run: episode e always runs layout seed + e
        grown = mine.get("episodes", 0) > saved.get("episodes", 0)
        if grown:
            saved["episodes"] = mine["episodes"]
        if saved != mine:
            diff = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
            raise FileExistsError(
                f"{out} holds a run with a different configuration (differs in: "
                f"{', '.join(diff)}); resume it with the same options (or more --episodes) "
                "or choose another --out"
            )
        if grown:
            config_path.write_text(json.dumps({**saved, **cfg.to_json()}, indent=2))
        return True
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(
            f"{out} exists and is not an evaluation run of vlar (no config.json); choose "
            "another --out"
        )
    out.mkdir(parents=True, exist_ok=True)
    config_path.write_text(json.dumps(cfg.to_json(), indent=2))
    return False


def summarise(episodes: list[dict], tasks: list[str]) -> dict:
    """Per-task and overall success (95% Wilson interval), length and speed."""

    def block(eps: list[dict]) -> dict:
        n = len(eps)
        wins = sum(e["success"] for e in eps)
        lo, hi = wilson_interval(wins, n)
        ran = [e for e in eps if not e.get("error")]  # a failed job ran no steps
        steps = sum(e["length"] for e in ran)
        seconds = sum(e["wall_time_s"] for e in ran)
        return {
            "episodes": n,
            "successes": wins,
            "success_rate": wins / n if n else float("nan"),
            "ci95": [lo, hi],
            "errors": sum(1 for e in eps if e.get("error")),
            "mean_length": steps / len(ran) if ran else float("nan"),
            "steps_per_second": steps / seconds if seconds else float("nan"),
        }

    per_task = {t: block([e for e in episodes if e["task"] == t]) for t in tasks}
    return {"tasks": per_task, "overall": block(episodes)}


def format_table(result: dict) -> str:
    errors = bool(result["overall"].get("errors"))  # the column only when a job failed
    rows = [("task", "episodes", "success", "95% CI", "mean length", "steps/s")]
    rows[0] += ("errors",) * errors
    items = list(result["tasks"].items()) + [("overall", result["overall"])]
    for name, r in items:
        lo, hi = r["ci95"]
        rows.append(
            (
                name,
                str(r["episodes"]),
                f"{100 * r['success_rate']:.1f}%",
                f"[{100 * lo:.1f}, {100 * hi:.1f}]",
                f"{r['mean_length']:.1f}",
                f"{r['steps_per_second']:.0f}",
            )
            + (str(r.get("errors", 0)),) * errors
        )
    return text_table(rows[0], rows[1:], total=True)


def evaluate(cfg: EvalConfig, *, progress: bool = True) -> dict:
    """Run (or resume) the evaluation ``cfg`` and return its results (also in results.json).

    Episodes run on ``cfg.backend`` (see :mod:`vlar_torchrl.evaluation.backends`) and are
    logged as they finish; an interrupted run (Ctrl-C, a kill) continues where it stopped
    when run again, whatever the backend.
    """
    cfg.validate()
    tasks = resolve_tasks(cfg.suite)
    resuming = _check_out_dir(cfg)
    out = Path(cfg.out)
    mcap_path = out / "eval.mcap"
    done = read_episodes(mcap_path) if resuming and mcap_path.exists() else []
    finished = {(e["task"], e["episode_index"]) for e in done}
    jobs = []
    for task in tasks:
        todo = [e for e in range(cfg.episodes) if (task, e) not in finished]
        jobs += [
            EpisodeJob(task, tuple(todo[i : i + cfg.num_envs]))
            for i in range(0, len(todo), cfg.num_envs)
        ]
    factory = load_policy_factory(cfg.policy)
    env_cfg = policy_env_config(cfg.env, factory, cfg.policy_kwargs())
    bar = tqdm(
        total=len(tasks) * cfg.episodes,
        initial=len(finished),
        desc=f"eval ({cfg.backend})",
        unit="ep",
        disable=not progress,
    )
    log = EpisodeLogWriter(
        mcap_path, resume=resuming, metadata={"config": json.dumps(cfg.to_json())}
    )
    try:
        with make_backend(cfg.backend, cfg, cfg.workers, cfg.ray_address) as backend:
            for outcome in run_jobs(backend, jobs):
                done.append(_log_outcome(log, cfg, outcome))
                bar.update(1)
    finally:
        log.close()
        bar.close()
    result = summarise(done, tasks)
    result["config"] = cfg.to_json()
    result["env_used"] = dataclasses.asdict(env_cfg)  # with the policy's requirements
    (out / "results.json").write_text(json.dumps(result, indent=2))
    return result


def _log_outcome(log: EpisodeLogWriter, cfg: EvalConfig, outcome: EpisodeOutcome) -> dict:
    """Write one episode (or the failure of one) to the log; return its summary."""
    summary = {
        "episode": f"{outcome.task}/{outcome.episode_index}",
        "task": outcome.task,
        "episode_index": outcome.episode_index,
        "episode_seed": cfg.seed + outcome.episode_index,
        "policy": cfg.policy,
        "attempts": outcome.attempts,
    }
    if outcome.error is not None:
        summary.update(
            success=False,
            length=0,
            first_success_step=None,
            wall_time_s=0.0,
            error=outcome.error,
        )
        summary["return"] = 0.0
        log.write_summary(summary)
        return summary
    payload = dict(outcome.payload)
    arrays = {
        k: payload.pop(k) for k in ("states", "actions", "rewards", "successes", "images", "search")
    }
    if payload["episode_seed"] != summary["episode_seed"]:
        raise RuntimeError(
            f"episode {summary['episode']} ran layout seed {payload['episode_seed']}, "
            f"expected {summary['episode_seed']}"
        )
    summary.update(payload)
    log.write_episode(summary, **arrays)
    return summary
