"""The learned world model's own branches, replayed in the simulator: labels for its
success head where the search reads it (issue 16).

A state world model's success head is trained on recorded episodes, where its input is
a real state. The horizon search asks it about the states the model itself imagines,
several steps into a branch, and there it says "success" where the real branch would not
(around ACT, the base's own child of peg-insert-side in most decisions, which blocks every
correction) and misses corrections that do succeed. This stage records what the head is
asked: from states the base policy visits in episodes it fails (``episodes_per_task``
layouts from ``seed``; ``roots_per_task`` live states drawn among their frames; with
``roots_from="reasoner"`` the episodes are the reasoner's own, searching with the model), the
reasoner's horizon search imagines its k root children for ``H + R`` steps in the learned
model, which for the recording never ends a branch at predicted success
(:attr:`~vlar_torchrl.world_models.StateEnsembleWorldModel.ends_on_success`), so every
branch runs its full length. Every step's input (the imagined state, the executed action)
is kept, and the same actions are then executed from the same exact root state in the
simulator: a step's label is whether the real branch has succeeded by then.
``vlar train success-head`` fine-tunes the head on them.

The simulator only labels training data, on layouts of their own (``seed``); the search
that uses the tuned model never sees it.

``branches.safetensors`` holds ``states`` ``[G, T, S]`` and ``actions`` ``[G, T, A]``
(the model's input at each step of each branch), ``labels`` ``[G, T]`` (the simulator's
success by that step), ``predicted`` ``[G, T]`` (the model's success probability there),
and per branch ``root`` (its root's index within the task), ``child``, ``episode_seed``,
``step``, ``task`` (an index into ``info.json``'s ``tasks``) and ``model_task`` (into the
model's ``config.tasks``; -1 for a task-blind model); for a model that reads the previous
states and actions, ``histories`` ``[G, T, K * (S + A)]`` as well. The stage writes into
``<out>.partial`` task by task (:mod:`~vlar_torchrl.trainers.task_parts`); the same
command resumes an interrupted collection at its next task.

Example:
    >>> from vlar_torchrl.trainers.branch_replay import CollectBranchesConfig
    >>> CollectBranchesConfig(world_model="wm", roots_per_task=0).validate()
    Traceback (most recent call last):
    ...
    ValueError: roots_per_task must be >= 1, got 0
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from tensordict import TensorDict
from vlar_torchrl.envs import resolve_tasks

from vlar_torchrl.components import ReasonerPolicyArgs, SimulatorWorldModelSpec
from vlar_torchrl.policies.registry import parse_json_object
from vlar_torchrl.world_models import StateEnsembleWorldModel
from vlar_torchrl.world_models.state_ensemble import SUCCESS_PROBABILITY
from vlar_torchrl.world_models.state_history import HISTORY

from .siblings import failed_states, search_roots
from .task_parts import collect_task_parts, load_task_parts, publish_task_parts

__all__ = [
    "BranchRecorder",
    "CollectBranchesConfig",
    "collect_branches",
    "load_branches",
    "replay_in_simulator",
]

FILE = "branches.safetensors"
RUN_CONFIG = "collect_branches_config.json"
STATE = ("observation", "state")
ROOTS_FROM = ("base", "reasoner")


@dataclass
class CollectBranchesConfig:
    """A collection of the world model's branches (``vlar collect-branches``).

    Attributes:
        world_model: the folder of a trained
            :class:`~vlar_torchrl.world_models.StateEnsembleWorldModel`.
        reasoner_args: the reasoner's options but the world model (a JSON object string:
            the ``reasoner`` policy's ``prior``, ``base``, ``base_args``, ``value``,
            ``rollout_policy``, ``horizon``...), as the evaluation passes them.
        suite: the tasks (a suite name or comma-separated tasks).
        episodes_per_task: episodes per task, searched for failures.
        roots_from: who acts in those episodes: ``"base"`` (the base policy alone: the
            states the base fails from) or ``"reasoner"`` (the reasoner itself, searching
            with ``world_model``: the states it still fails from, where a model tuned
            once is wrong now; a second round of the tuning, as DAgger collects where the
            learner goes).
        roots_per_task: states searched from per task (fewer when its episodes fail less).
        roots_per_search: roots searched together (one batched rollout).
        max_steps: length of the base policy's episodes.
        seed: the episodes' layout seeds start here (keep it away from evaluation seeds).
        out: the folder written (must not exist, unless resuming).
    """

    world_model: Path = Path("world-model")
    reasoner_args: str = "{}"
    suite: str = "mw-dev"
    episodes_per_task: int = 16
    roots_from: str = "base"
    roots_per_task: int = 64
    roots_per_search: int = 16
    max_steps: int = 300
    seed: int = 60_000
    out: Path = Path("data/branches")

    def validate(self) -> None:
        for name in ("episodes_per_task", "roots_per_task", "roots_per_search", "max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.roots_from not in ROOTS_FROM:
            raise ValueError(f"roots_from must be one of {ROOTS_FROM}, got {self.roots_from!r}")
        args = parse_json_object(self.reasoner_args, "reasoner_args")
        if "world_model" in args:
            raise ValueError(
                "reasoner_args must not set world_model: the collection's world model is "
                "--world-model (the learned one; the simulator labels its branches)"
            )
        resolve_tasks(self.suite)  # an unknown task is named here, before any episode

    def to_json(self) -> dict:
        return json.loads(json.dumps(asdict(self), default=str))

    def specs(self):
        """The reasoner around the learned world model, and the simulator's spec (whose
        env gives exact states to replay from)."""
        args = {**parse_json_object(self.reasoner_args, "reasoner_args")}
        learned = ReasonerPolicyArgs.from_dict({**args, "world_model": str(self.world_model)})
        spec = learned.to_spec()
        if spec.planner.type != "horizon":
            raise ValueError(
                f"the branches recorded are the horizon search's; reasoner_args selects the "
                f"{spec.planner.type} planner"
            )
        return spec, replace(spec, world_model=SimulatorWorldModelSpec())


class BranchRecorder:
    """:func:`~vlar_torchrl.search.imagine.imagine`'s ``trace``: the world model's input
    at every step of every row (the state it steps from under ``state_key``, the executed
    action) and the success probability it predicted from them (``probability_key`` of
    the next state), for one rollout of ``rows`` rows and ``steps`` steps (:meth:`start`
    first)."""

    def __init__(self, state_key=STATE, action_key="action", probability_key=SUCCESS_PROBABILITY):
        self.state_key, self.action_key = state_key, action_key
        self.probability_key = probability_key
        self.states = self.actions = self.predicted = self.histories = None

    def start(
        self, rows: int, steps: int, state_dim: int, action_dim: int, history_dim: int = 0
    ) -> None:
        """Empty records for ``rows`` rows of ``steps`` steps (``history_dim``: the width
        of the model's ``("observation", "history")`` input, recorded as well; 0: none)."""
        self.states = torch.full((rows, steps, state_dim), float("nan"))
        self.actions = torch.full((rows, steps, action_dim), float("nan"))
        self.predicted = torch.full((rows, steps), float("nan"))
        self.histories = (
            torch.full((rows, steps, history_dim), float("nan")) if history_dim else None
        )

    def __call__(self, t: int, rows: torch.Tensor, next_states, step) -> None:
        if self.states is None:
            raise RuntimeError("BranchRecorder.start() was not called before the rollout")
        rows = rows.cpu()
        n = rows.numel()
        self.states[rows, t] = step.get(self.state_key).reshape(n, -1).float().cpu()
        self.actions[rows, t] = step.get(self.action_key).reshape(n, -1).float().cpu()
        self.predicted[rows, t] = next_states.get(self.probability_key).reshape(n).float().cpu()
        if self.histories is not None:
            self.histories[rows, t] = step.get(HISTORY).reshape(n, -1).float().cpu()


def replay_in_simulator(simulator, sim_states: torch.Tensor, actions: torch.Tensor):
    """``[N, T]``: whether executing ``actions`` ``[N, T, A]`` from the exact
    ``sim_states`` ``[N, ...]`` in ``simulator`` (a
    :class:`~vlar_torchrl.world_models.SimulatorWorldModel`) has succeeded by each step.
    One simulator call per step for all rows; a row that succeeded is not stepped on."""
    if not bool(torch.isfinite(actions).all()):
        raise ValueError("actions hold NaN: every branch must have run all its steps")
    n, steps = actions.shape[:2]
    hit = torch.zeros(n, steps, dtype=torch.bool)
    state, done = sim_states, torch.zeros(n, 1, dtype=torch.bool)
    for t in range(steps):
        td = TensorDict({"sim_state": state, "action": actions[:, t], "done": done}, [n])
        nxt = simulator.step(td).get("next")
        hit[:, t] = nxt.get("success").reshape(n).bool() | (hit[:, t - 1] if t else False)
        state = nxt.get("sim_state")
        done = nxt.get("done").reshape(n, 1).bool() | hit[:, t : t + 1]
    return hit


def _task(cfg: CollectBranchesConfig, task: str, index: int, specs) -> dict | None:
    learned, simulated = specs
    env, roots = failed_states(
        task,
        cfg.episodes_per_task,
        cfg.roots_per_task,
        cfg.max_steps,
        cfg.seed,
        simulated,
        acting=learned if cfg.roots_from == "reasoner" else None,
        also=(learned,),
    )
    if roots is None:
        env.close()
        return None
    reasoner = learned.build(task, env)
    planner, model = reasoner.planner, reasoner.planner.world_model
    if not isinstance(model, StateEnsembleWorldModel):
        env.close()
        raise ValueError(
            f"{cfg.world_model} is a {type(model).__name__}; the branches label a state "
            "world model's success head (vlar train world-model)"
        )
    simulator = SimulatorWorldModelSpec().build(task, env)
    horizon = planner.config
    k, steps = horizon.num_children, horizon.horizon + horizon.continuation
    cfg_model = model.config
    recorder = BranchRecorder()
    planner.trace, model.ends_on_success = recorder, False
    parts = {
        key: []
        for key in ("states", "actions", "labels", "predicted", "root", "child", "model_task")
    }
    try:
        for start, batch in zip(
            range(0, roots.shape[0], cfg.roots_per_search), roots.split(cfg.roots_per_search)
        ):
            rows = batch.shape[0] * k
            recorder.start(
                rows, steps, cfg_model.state_dim, cfg_model.action_dim, cfg_model.history_dim
            )
            search_roots(batch, reasoner)
            # rows are root-major: row r * k + c is child c of root r
            exact = batch.get("sim_state").repeat_interleave(k, 0)
            parts["labels"].append(replay_in_simulator(simulator, exact, recorder.actions))
            parts["states"].append(recorder.states)
            parts["actions"].append(recorder.actions)
            parts["predicted"].append(recorder.predicted)
            if recorder.histories is not None:
                parts.setdefault("histories", []).append(recorder.histories)
            parts["model_task"].append(_model_task(model, batch, k))
            parts["root"].append(torch.arange(start, start + batch.shape[0]).repeat_interleave(k))
            parts["child"].append(torch.arange(k).repeat(batch.shape[0]))
    finally:
        planner.trace, model.ends_on_success = None, True
        env.close()
    out = {key: torch.cat(values) for key, values in parts.items()}
    n = roots.shape[0]
    for key, name in (("episode_seed", "episode_seed"), ("step", "step_count")):
        out[key] = roots.get(name).reshape(n, -1)[:, 0].long().repeat_interleave(k)
    out["task"] = torch.full((n * k,), index, dtype=torch.long)
    return out


def _model_task(model, batch, k: int) -> torch.Tensor:
    """Each row's task index in the model's ``config.tasks`` ``[rows]`` (-1: task-blind)."""
    ens = model.ensemble
    if ens.config.tasks is None:
        return torch.full((batch.shape[0] * k,), -1, dtype=torch.long)
    return ens.task_index(batch.get("language_instruction")).repeat_interleave(k)


def collect_branches(cfg: CollectBranchesConfig, *, progress: bool = True) -> dict:
    """Record and replay the branches of every task of ``cfg.suite`` into ``cfg.out``
    (resumable task by task)."""
    cfg.validate()
    tasks, specs = resolve_tasks(cfg.suite), cfg.specs()
    partial, merged = collect_task_parts(
        cfg.out,
        cfg.to_json(),
        RUN_CONFIG,
        tasks,
        lambda task, index: _task(cfg, task, index, specs),
        desc="branches",
        empty_message=f"no failed episode among {cfg.episodes_per_task}; no roots",
        progress=progress,
    )
    if merged is None:
        raise ValueError(
            f"no task of {cfg.suite} had a failed episode among {cfg.episodes_per_task}: "
            "no branch to label; raise --episodes-per-task or use a weaker base"
        )
    threshold = StateEnsembleWorldModel.from_pretrained(cfg.world_model).config.success_threshold
    said = merged["predicted"] >= threshold
    real = merged["labels"]
    info = {
        "tasks": list(tasks),
        "branches": int(real.shape[0]),
        "steps": int(real.shape[1]),
        "real_successes": int(real[:, -1].sum()),
        "predicted_successes": int(said.any(1).sum()),
        "both": int((said.any(1) & real[:, -1]).sum()),
    }
    out = publish_task_parts(partial, cfg.out, FILE, merged, info)
    return {"out": str(out), **info}


def load_branches(root: str | Path) -> tuple[dict, dict]:
    """The tensors and ``info.json`` of a ``collect_branches`` folder, checked."""
    data = load_task_parts(root, FILE, "vlar collect-branches")
    info = json.loads((Path(root) / "info.json").read_text())
    g, t = data["labels"].shape
    for key in ("states", "actions", "predicted", "histories"):
        if key in data and tuple(data[key].shape[:2]) != (g, t):
            raise ValueError(
                f"{Path(root) / FILE}: {key} {tuple(data[key].shape)} do not match labels {(g, t)}"
            )
    return data, info
