"""The evaluation runner: any TensorDict policy, on a benchmark's batched envs, logged to MCAP.

The envs come from the run's benchmark (``EvalConfig.benchmark``, Meta-World by default;
see :mod:`vlar_torchrl.benchmarks`): its tasks and suites, its env config and
``make_batched_env``, and its scripted expert for ``policy="expert"``.

Episode ``e`` of every task runs the layout of episode seed ``seed + e``, so layouts do not
depend on how episodes are batched (a neural policy's batched forward pass may still differ
in the last float bits between batch sizes; backends and worker counts run the same
batches). A run writes into its output folder:

* ``config.json`` - the resolved :class:`EvalConfig`;
* ``eval.mcap`` - every episode (camera, state, action, reward, success per step, and a
  summary per episode), see :mod:`vlar_torchrl.evaluation.mcap_log`;
* ``results.json`` - success per task and overall with 95% Wilson intervals, mean episode
  length and steps per second, and the reasoner's searches and their fallbacks to the
  base policy's action (see :mod:`~vlar_torchrl.evaluation.summary`; more than half
  fallen back in a task prints one warning line), written once the run finished. It is
  strict JSON: a number that is not finite (the success rate of a task without episodes,
  the mean length and speed of a run whose episodes all failed) is written as ``null``;
  :func:`evaluate` returns it as NaN;
* ``.lock`` - held (``fcntl.flock``) while a run writes the folder, so a second run on the
  same folder is refused at once (naming the first run's process id) instead of losing
  episodes; the OS releases it when the run ends, however it ends.

Running the same command again on the same folder continues where it stopped: finished
episodes are read back from ``eval.mcap`` and never run or counted twice. The same command
with more ``episodes`` extends a finished run with the next layouts. Another configuration
is refused, except in a folder that holds no finished episode (a run that failed at its
start): that folder is replaced, with one printed line. A damaged ``eval.mcap`` (see
:func:`~vlar_torchrl.evaluation.mcap_log.check_log`; a killed run's unfinished last
episode is no damage) is not resumed: the error names the file and says how to go on.

Examples:
    >>> import tempfile
    >>> from vlar_torchrl.evaluation import EvalConfig, evaluate
    >>> cfg = EvalConfig(suite="reach", episodes=2, num_envs=2, out=tempfile.mkdtemp() + "/run")
    >>> result = evaluate(cfg, progress=False)
    >>> result["overall"]["episodes"], result["overall"]["success_rate"]
    (2, 1.0)
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from tqdm.auto import tqdm

from vlar_torchrl.benchmarks import (
    DEFAULT_BENCHMARK,
    Benchmark,
    env_config_for,
    get_benchmark,
    policy_factory,
)
from vlar_torchrl.checks import check_writable_folder
from vlar_torchrl.components.flags import ReasonerFlags, flag_options, merge_options
from vlar_torchrl.envs import MetaWorldConfig  # the default benchmark's env config
from vlar_torchrl.policies.registry import (
    check_policy_args,
    inline_options,
    parse_json_object,
)
from vlar_torchrl.policies.serving import check_policy_tasks

from .backends import BACKENDS, EpisodeJob, EpisodeOutcome, make_backend, run_jobs
from .mcap_log import (
    DamagedLogError,
    EpisodeLogWriter,
    check_log,
    damaged_resume_message,
    json_safe,
    recorded_episodes,
)
from .policy_env import policy_env_config
from .summary import fallback_warning, format_table, search_counts, summarise

__all__ = [
    "EvalConfig",
    "RunInProgressError",
    "evaluate",
    "format_table",
    "output_lock",
    "policy_env_config",
    "summarise",
]


@dataclass
class EvalConfig:
    """What to evaluate, on what, and where to write it.

    Attributes:
        policy: a registered policy name, ``expert`` (the benchmark's scripted expert), or
            an import path ``module:factory`` of a factory
            ``factory(task, env, **policy_args) -> TensorDict policy``.
        policy_args: keyword arguments of the factory, as a JSON object string, or the
            path of a JSON or YAML file holding them (read once: the run's
            ``config.json`` stores the options themselves).
        suite: a suite (``mw-dev``, ``mt50``, ``easy``...), a task, or a comma-separated
            list, of the benchmark; the default ``mw-dev`` stands for the benchmark's
            ``default_suite`` when the benchmark has no suite of that name.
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
        benchmark: the benchmark (``metaworld``, ``point-mass``, a registered name, or an
            import path ``package.module:attribute``), see :mod:`vlar_torchrl.benchmarks`.
            ``config.json`` names it only when it is not ``metaworld``, so Meta-World runs
            written before benchmarks existed resume unchanged.
        env: environment options: the benchmark's env config (``--env.max-steps``...); a
            Meta-World config given for another benchmark is converted (its changed fields
            carried over, see :func:`~vlar_torchrl.benchmarks.env_config_for`).
        reasoner: the ``reasoner`` policy's options as typed flags
            (``--reasoner.alpha 0.3 --reasoner.horizon.continuation 24``, see
            :class:`~vlar_torchrl.components.flags.ReasonerFlags`), merged over
            ``policy_args`` (a flag wins) when the run is checked; ``config.json`` then
            holds the merged options in ``policy_args``.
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
    benchmark: str = DEFAULT_BENCHMARK
    env: MetaWorldConfig = field(default_factory=MetaWorldConfig)
    reasoner: ReasonerFlags = field(default_factory=ReasonerFlags)

    def __post_init__(self) -> None:
        try:
            bench = get_benchmark(self.benchmark)
        except (ValueError, TypeError):  # validate() says why
            return
        self.env = env_config_for(bench, self.env, MetaWorldConfig())
        if self.suite == _DEFAULT_SUITE and _DEFAULT_SUITE not in bench.suites():
            self.suite = bench.default_suite

    def get_benchmark(self) -> Benchmark:
        """The run's benchmark (``ValueError`` for an unknown name)."""
        return get_benchmark(self.benchmark)

    def validate(self) -> None:
        bench = self.get_benchmark()
        if not isinstance(self.env, bench.config_type):
            raise ValueError(
                f"env must be a {bench.config_type.__name__} for benchmark {bench.name!r}, "
                f"got {type(self.env).__name__}"
            )
        bench.resolve_tasks(self.suite)
        self.env.validate()
        self.policy_args = inline_options(self.policy_args, "policy_args")
        flags = flag_options(self.reasoner)
        if flags:
            if self.policy != "reasoner":
                raise ValueError(
                    f"--reasoner.* options ({', '.join(sorted(flags))}) are the reasoner "
                    f"policy's, but the policy is {self.policy!r}: add --policy reasoner, "
                    "or give this policy's options in --policy-args"
                )
            merged = merge_options(self.policy_kwargs(), flags)
            self.policy_args = json.dumps(merged, sort_keys=True)
            self.reasoner = ReasonerFlags()  # merged: the run is its policy_args
        factory = policy_factory(bench, self.policy)
        check_policy_args(factory, self.policy_kwargs(), self.policy)
        tasks = bench.resolve_tasks(self.suite)
        check_policy_tasks(
            factory, self.policy_kwargs(), {t: bench.instruction_for(t) for t in tasks}
        )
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
        check_writable_folder(self.out, "--out")

    def policy_kwargs(self) -> dict:
        return parse_json_object(self.policy_args, "policy_args")

    def to_json(self) -> dict:
        data = dataclasses.asdict(self)
        data["out"] = str(self.out)
        if data["benchmark"] == DEFAULT_BENCHMARK:  # as before benchmarks: runs resume
            del data["benchmark"]
        if not flag_options(self.reasoner):  # merged into policy_args by validate()
            del data["reasoner"]
        return data


_DEFAULT_SUITE = "mw-dev"
_PLACEMENT = ("out", "backend", "workers", "ray_address", "parallel")
LOCK_NAME = ".lock"
#: what a run writes into its folder (replaced together when it holds no finished episode)
_RUN_FILES = (
    "config.json",
    "config.json.tmp",
    "eval.mcap",
    "eval.mcap.tmp",
    "results.json",
    "results.json.tmp",
)


class RunInProgressError(FileExistsError):
    """Another evaluation is writing the same output folder."""


@contextlib.contextmanager
def output_lock(out: str | os.PathLike):
    """Hold the exclusive lock of the run folder ``out`` (created if missing).

    An OS lock (``fcntl.flock`` on ``out/.lock``, which records the holder's process id):
    a second holder is refused at once with :class:`RunInProgressError`, and the lock
    goes with the process that holds it, whether it returns, raises or is killed.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            raise RunInProgressError(
                f"{out} is in use by another evaluation (pid {holder}): two runs on one "
                "folder would lose episodes; wait for that run to end (or stop it), or "
                "choose another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock; the file stays (removing it would race)


def _write_json(path: Path, data) -> None:
    """Strict JSON (no NaN), written whole or not at all."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(json_safe(data), indent=2, allow_nan=False))
    os.replace(tmp, path)


def _foreign(out: Path) -> bool:
    """``out`` holds files but no run of vlar."""
    if not out.exists():
        return False
    if not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a folder; choose another --out")
    others = [p for p in out.iterdir() if p.name != LOCK_NAME]
    return bool(others) and not (out / "config.json").exists()


def _refuse_foreign(out: Path) -> None:
    if _foreign(out):
        raise FileExistsError(
            f"{out} exists and is not an evaluation run of vlar (no config.json); choose "
            "another --out"
        )


def _saved_config(config_path: Path) -> tuple[dict | None, str | None]:
    """The saved configuration, or ``None`` and why it cannot be read."""
    try:
        saved = json.loads(config_path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        return None, str(err)
    if not isinstance(saved, dict):
        return None, f"it holds a JSON {type(saved).__name__}, not an object"
    return saved, None


def _difference(saved: dict, cfg: EvalConfig) -> tuple[list[str], bool]:
    """The options in which ``cfg`` differs from the saved run (those that change
    results), and whether it asks for more episodes."""
    saved, mine = dict(saved), cfg.to_json()
    for where in _PLACEMENT:  # where episodes run does not change their results
        saved.pop(where, None), mine.pop(where, None)
    # more episodes per task extend a run: episode e always runs layout seed + e
    try:
        grown = int(mine["episodes"]) > int(saved.get("episodes", 0))
    except (TypeError, ValueError):  # an edited file: the comparison below says so
        grown = False
    if grown:
        saved["episodes"] = mine["episodes"]
    # an env option added since the run was saved ran at its default value
    if isinstance(saved.get("env"), dict) and dataclasses.is_dataclass(cfg.env):
        defaults = _field_defaults(type(cfg.env))
        saved["env"] = {**{k: v for k, v in defaults.items() if k in mine["env"]}, **saved["env"]}
        # and one removed since, saved at the value the env still has, changed nothing
        removed = getattr(type(cfg.env), "REMOVED_OPTIONS", {})
        saved["env"] = {
            k: v for k, v in saved["env"].items() if k not in removed or v != removed[k]
        }
    # the policy's options are JSON: the order of their keys does not change results
    for options in (saved, mine):
        options["policy_args"] = _parsed_options(options.get("policy_args"))
    diff = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
    return diff, grown


def _field_defaults(config_type) -> dict:
    """The JSON values of a config dataclass's fields that have a default."""
    defaults = {}
    for f in dataclasses.fields(config_type):
        if f.default is not dataclasses.MISSING:
            defaults[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            defaults[f.name] = f.default_factory()
    return json.loads(json.dumps(defaults, default=str))


def _parsed_options(text):
    """``policy_args`` as the object it encodes (key order aside), else unchanged."""
    if not isinstance(text, str):
        return text
    try:
        return json.loads(text)
    except ValueError:
        return text


def _check_out_dir(cfg: EvalConfig) -> tuple[bool, list[dict]]:
    """Create the output folder, or accept it for resuming (under its lock).

    Returns whether the run resumes, and the summaries of the episodes it already
    finished.
    """
    out = Path(cfg.out)
    config_path, mcap_path = out / "config.json", out / "eval.mcap"
    _refuse_foreign(out)
    finished = []
    if mcap_path.exists():
        check = check_log(mcap_path, recorded_episodes(out))
        if check.damage is not None:
            raise DamagedLogError(damaged_resume_message(check))
        finished = check.summaries
    else:  # what a results.json counts is in no log (moved away): it is stale
        (out / "results.json").unlink(missing_ok=True)
    if config_path.exists():
        saved, unreadable = _saved_config(config_path)
        diff, grown = ([], False) if saved is None else _difference(saved, cfg)
        if (unreadable or diff) and not finished:  # a run that failed at its start
            why = f"an unreadable {config_path.name}" if unreadable else "another configuration"
            print(
                f"vlar: {out} holds no finished episode (its run, with {why}, stopped "
                "before its first); replacing it with this run",
                file=sys.stderr,
            )
            for name in _RUN_FILES:
                (out / name).unlink(missing_ok=True)
            _write_json(config_path, cfg.to_json())
            return False, []
        if unreadable:
            raise ValueError(
                f"{config_path} cannot be read as a run configuration ({unreadable}), and "
                f"{out} holds {len(finished)} finished episode(s): restore the file (or "
                "move the folder away) to resume, or choose another --out"
            )
        if diff:
            raise FileExistsError(
                f"{out} holds a run with a different configuration (differs in: "
                f"{', '.join(diff)}); resume it with the same options (or more --episodes) "
                "or choose another --out"
            )
        if grown:
            _write_json(config_path, {**saved, **cfg.to_json()})
        return True, finished
    _write_json(config_path, cfg.to_json())
    return False, finished


def evaluate(cfg: EvalConfig, *, progress: bool = True) -> dict:
    """Run (or resume) the evaluation ``cfg`` and return its results (also in results.json).

    Episodes run on ``cfg.backend`` (see :mod:`vlar_torchrl.evaluation.backends`) and are
    logged as they finish; an interrupted run (Ctrl-C, a kill) continues where it stopped
    when run again, whatever the backend.
    """
    cfg.validate()
    out = Path(cfg.out)
    _refuse_foreign(out)  # before writing a lock into someone else's folder
    with output_lock(out):
        return _evaluate(cfg, progress)


def _evaluate(cfg: EvalConfig, progress: bool) -> dict:
    bench = cfg.get_benchmark()
    tasks = bench.resolve_tasks(cfg.suite)
    resuming, done = _check_out_dir(cfg)
    out = Path(cfg.out)
    mcap_path = out / "eval.mcap"
    finished = {(e["task"], e["episode_index"]) for e in done}
    jobs = []
    for task in tasks:
        todo = [e for e in range(cfg.episodes) if (task, e) not in finished]
        jobs += [
            EpisodeJob(task, tuple(todo[i : i + cfg.num_envs]))
            for i in range(0, len(todo), cfg.num_envs)
        ]
    factory = policy_factory(bench, cfg.policy)
    env_cfg = policy_env_config(cfg.env, factory, cfg.policy_kwargs())
    log = EpisodeLogWriter(
        mcap_path,
        resume=resuming,
        metadata={"config": json.dumps(cfg.to_json())},
        step_ns=round(1e9 / bench.fps),
    )
    bar = tqdm(
        total=len(tasks) * cfg.episodes,
        initial=len(finished),
        desc=f"eval ({cfg.backend})",
        unit="ep",
        disable=not progress,
    )
    try:
        with make_backend(cfg.backend, cfg, cfg.workers, cfg.ray_address) as backend:
            for outcome in run_jobs(backend, jobs):
                done.append(_log_outcome(log, cfg, outcome, bench))
                bar.update(1)
    finally:
        log.close()
        bar.close()
    result = summarise(done, tasks)
    result["config"] = cfg.to_json()
    result["env_used"] = dataclasses.asdict(env_cfg)  # with the policy's requirements
    _write_json(out / "results.json", result)
    warning = fallback_warning(result)
    if warning is not None:
        print(warning, file=sys.stderr)
    return result


def _log_outcome(log: EpisodeLogWriter, cfg: EvalConfig, outcome: EpisodeOutcome, bench) -> dict:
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
    summary.update(search_counts(arrays["search"]))  # the reasoner's; 0 for other policies
    scene = getattr(bench, "scene_poses", None)  # optional member of the Benchmark protocol
    poses = scene(outcome.task, arrays["states"]) if scene is not None else None
    log.write_episode(summary, **arrays, poses=poses)
    return summary
