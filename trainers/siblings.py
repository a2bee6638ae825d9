"""The search's own siblings, recorded to teach a value to rank them (issue 16).

The horizon search chooses among the k children of a root by their scores after ``H + R``
imagined steps. A value trained on recorded episodes (demonstrations, the base's rollouts)
predicts an episode's outcome well but ranks these siblings poorly: they are states a few
corrections apart, which no recorded episode compares. This stage records exactly what
the search compares, with the simulator as the world model: from states the base policy
visits in episodes it fails (``episodes_per_task`` episodes on layouts from ``seed``;
``roots_per_task`` states drawn among their live frames), the default search's k
children are imagined for ``H + R`` steps by the base policy in the simulator, and every
imagined state is kept with the simulator's score of it (the oracle value:
``clamp(reward / reward_scale, 0, 1)``, 1 at success). ``vlar train value --siblings``
then adds a ranking loss among the children of a root at each step.

The children are the search's own (:class:`~vlar_torchrl.search.horizon.HorizonPlanner`
at ``horizon``, one expansion, its correction streams keyed by the root's episode seed
and step), recorded through :func:`~vlar_torchrl.search.imagine.imagine`'s ``trace``.

The groups of k imagined branches of one root are not episodes, so the file is not a
LeRobot dataset: ``siblings.safetensors`` holds ``states`` ``[G, k, T, D]`` (NaN after a
branch ended), ``labels`` ``[G, k, T]``, ``correction`` ``[G, k, A]``, and per root
``episode_seed``, ``step`` and ``task`` (an index into ``info.json``'s ``tasks``).
The stage writes into ``<out>.partial`` (one file per finished task) and renames it to
``out`` when done; the same command resumes an interrupted collection at its next task.

Example:
    >>> from vlar_torchrl.trainers.siblings import CollectSiblingsConfig
    >>> CollectSiblingsConfig(roots_per_task=0).validate()
    Traceback (most recent call last):
    ...
    ValueError: roots_per_task must be >= 1, got 0
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env, resolve_tasks

from vlar_torchrl.components import (
    BasePolicySpec,
    OracleValueSpec,
    ReasonerSpec,
)
from vlar_torchrl.components.planner import HorizonPlannerSpec
from vlar_torchrl.policies.registry import parse_json_object
from vlar_torchrl.search.counter_rng import stream_key
from vlar_torchrl.search.horizon import HorizonConfig

from .task_parts import collect_task_parts, load_task_parts, publish_task_parts

__all__ = [
    "CollectSiblingsConfig",
    "SiblingRecorder",
    "collect_siblings",
    "failed_states",
    "load_siblings",
    "search_roots",
]

FILE = "siblings.safetensors"
RUN_CONFIG = "collect_siblings_config.json"


@dataclass
class CollectSiblingsConfig:
    """A sibling collection (``vlar collect-siblings``).

    Attributes:
        suite: the tasks (a suite name or comma-separated tasks).
        policy: the base policy (a registered name or ``module:factory``); it must read
            what the simulator gives without rendering (a state policy).
        policy_args: its factory's options, a JSON object string.
        horizon: the search whose children are recorded (one expansion).
        episodes_per_task: base-policy episodes per task, searched for failures.
        roots_per_task: states recorded from per task (fewer when its episodes fail less).
        roots_per_search: roots searched together (one batched rollout).
        max_steps: length of the base policy's episodes.
        seed: the episodes' layout seeds start here (keep it away from evaluation seeds).
        out: the folder written (must not exist, unless resuming).
    """

    suite: str = "mw-dev"
    policy: str = "drifting-expert"
    policy_args: str = "{}"
    horizon: HorizonConfig = field(default_factory=HorizonConfig)
    episodes_per_task: int = 16
    roots_per_task: int = 64
    roots_per_search: int = 16
    max_steps: int = 300
    seed: int = 60_000
    out: Path = Path("data/siblings")

    def validate(self) -> None:
        for name in ("episodes_per_task", "roots_per_task", "roots_per_search", "max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        self.horizon.validate()
        if self.horizon.num_expansions != 1:
            raise ValueError(
                f"horizon.num_expansions must be 1 (the root's children are recorded), got "
                f"{self.horizon.num_expansions}"
            )
        parse_json_object(self.policy_args, "policy_args")
        resolve_tasks(self.suite)  # an unknown task is named here, before any episode

    def to_json(self) -> dict:
        """The options as JSON values (paths as strings, tuples as lists)."""
        return json.loads(json.dumps(asdict(self), default=str))

    def spec(self) -> ReasonerSpec:
        """The reasoner whose search is recorded: simulator world model, oracle value."""
        base = BasePolicySpec(self.policy, parse_json_object(self.policy_args, "policy_args"))
        planner = HorizonPlannerSpec(horizon=self.horizon)
        return ReasonerSpec(base=base, value=OracleValueSpec(), planner=planner)


def failed_states(
    task: str, episodes: int, roots: int, max_steps: int, seed: int, spec, acting=None, also=()
):
    """``(env, roots)``: up to ``roots`` live states of the base policy's failed episodes
    (``episodes`` layouts from ``seed``), drawn with ``seed``; ``roots`` is ``None`` when
    every episode succeeded. ``spec`` is the :class:`ReasonerSpec` whose base acts, and
    whose environment requirements the episodes meet; ``acting``, a
    :class:`ReasonerSpec` too, makes its whole reasoner act instead of ``spec``'s base
    (the states the reasoner itself reaches and fails from); the env also meets the
    requirements of the specs ``also`` (the reasoners that will search from the roots)."""
    needs = {"render": False, **spec.env_requirements()}  # frames only where read
    for other in (acting, *also):
        if other is not None:
            needs.update({key: value for key, value in other.env_requirements().items() if value})
    env = make_batched_env(task, episodes, MetaWorldConfig(max_steps=max_steps, **needs))
    policy = spec.base.build(task, env) if acting is None else acting.build(task, env)
    seeds = torch.arange(seed, seed + episodes).reshape(-1, 1)
    # the layouts by seed alone: a reset tensordict holding "sim_state" would restore it
    start = env.reset(TensorDict({"episode_seed": seeds}, batch_size=[episodes]))
    with torch.no_grad():
        traj = env.rollout(max_steps, policy, tensordict=start, break_when_any_done=False)
    failed = ~traj.get(("next", "success")).reshape(episodes, -1).any(-1)
    # a frame is live until its episode's first done (the rollout runs on past it)
    done = traj.get(("next", "done")).reshape(episodes, -1).long()
    live = (done.cumsum(-1) - done) == 0
    index = (live & failed[:, None]).reshape(-1).nonzero().reshape(-1)
    if index.numel() == 0:
        return env, None
    g = torch.Generator().manual_seed(seed)
    pick = index[torch.randperm(index.numel(), generator=g)[:roots]]
    return env, traj.reshape(-1)[pick].exclude("next")


def search_roots(roots, reasoner):
    """The reasoner's planner from the ``[B]`` ``roots``: its statistics. The proposal is
    the base policy's action at each root (as the reasoner's), the search stream is keyed
    by ``(episode_seed, step_count)``, so any two values see the same root children."""
    roots = roots.clone()
    with torch.no_grad():
        proposal = reasoner.base_policy(roots.clone())["action"]
    roots.set(("reasoner", "proposal"), proposal)
    n = roots.batch_size[0]
    step = roots.get("step_count").reshape(n, -1)[:, 0].long()
    episode = roots.get("episode_seed").reshape(n, -1)[:, 0].long()
    roots.set(("reasoner", "rng_key"), stream_key(episode, step))
    return reasoner.planner.search(roots)[1]


class SiblingRecorder:
    """:func:`~vlar_torchrl.search.imagine.imagine`'s ``trace``: every imagined state
    (``state_key``) and its value (``value_key``) by row and step, for one rollout of
    ``rows`` rows and ``steps`` steps (:meth:`start` before each)."""

    def __init__(self, state_key=("observation", "state"), value_key="state_value"):
        self.state_key, self.value_key = state_key, value_key
        self.states = self.labels = None

    def start(self, rows: int, steps: int, dim: int) -> None:
        self.states = torch.full((rows, steps, dim), float("nan"))
        self.labels = torch.full((rows, steps), float("nan"))

    def __call__(self, t: int, rows: torch.Tensor, next_states, step=None) -> None:
        if self.states is None:
            raise RuntimeError("SiblingRecorder.start() was not called before the rollout")
        rows = rows.cpu()
        self.states[rows, t] = next_states.get(self.state_key).reshape(rows.numel(), -1).float()
        self.labels[rows, t] = next_states.get(self.value_key).reshape(-1).float().cpu()


def _task(cfg: CollectSiblingsConfig, task: str, index: int, spec: ReasonerSpec) -> dict | None:
    env, roots = failed_states(
        task, cfg.episodes_per_task, cfg.roots_per_task, cfg.max_steps, cfg.seed, spec
    )
    if roots is None:
        env.close()
        return None
    reasoner = spec.build(task, env)
    planner = reasoner.planner
    recorder = SiblingRecorder()
    planner.trace = recorder
    k, steps = cfg.horizon.num_children, cfg.horizon.horizon + cfg.horizon.continuation
    dim = roots.get(("observation", "state")).shape[-1]
    parts = {"states": [], "labels": [], "correction": []}
    try:
        for batch in roots.split(cfg.roots_per_search):
            recorder.start(batch.shape[0] * k, steps, dim)
            stats = search_roots(batch, reasoner)
            parts["states"].append(recorder.states.reshape(-1, k, steps, dim))
            parts["labels"].append(recorder.labels.reshape(-1, k, steps))
            parts["correction"].append(stats.get("child_correction").float().cpu())
    finally:
        planner.trace = None
        env.close()
    n = roots.shape[0]
    return {
        **{key: torch.cat(values) for key, values in parts.items()},
        "episode_seed": roots.get("episode_seed").reshape(n, -1)[:, 0].long(),
        "step": roots.get("step_count").reshape(n, -1)[:, 0].long(),
        "task": torch.full((n,), index, dtype=torch.long),
    }


def collect_siblings(cfg: CollectSiblingsConfig, *, progress: bool = True) -> dict:
    """Record the siblings of every task of ``cfg.suite`` into ``cfg.out`` (resumable)."""
    cfg.validate()
    tasks, spec = resolve_tasks(cfg.suite), cfg.spec()
    partial, merged = collect_task_parts(
        cfg.out,
        cfg.to_json(),
        RUN_CONFIG,
        tasks,
        lambda task, index: _task(cfg, task, index, spec),
        desc="siblings",
        empty_message=f"no failed episode among {cfg.episodes_per_task}; no roots",
        progress=progress,
    )
    if merged is None:
        raise ValueError(
            f"no task of {cfg.suite} had a failed episode among {cfg.episodes_per_task}: "
            "there is nothing to rank; raise --episodes-per-task or use a weaker base"
        )
    info = {
        "tasks": list(tasks),
        "roots": int(merged["states"].shape[0]),
        "children": int(merged["states"].shape[1]),
        "steps": int(merged["states"].shape[2]),
        "states": int(torch.isfinite(merged["labels"]).sum()),
    }
    out = publish_task_parts(partial, cfg.out, FILE, merged, info)
    return {"out": str(out), **info}


def load_siblings(root: str | Path) -> dict:
    """The tensors of a ``collect_siblings`` folder (see the module docstring), checked."""
    data = load_task_parts(root, FILE, "vlar collect-siblings")
    shape = data["states"].shape
    if data["labels"].shape != shape[:3]:
        raise ValueError(
            f"{Path(root) / FILE}: labels {tuple(data['labels'].shape)} do not match states "
            f"{tuple(shape)}"
        )
    return data
