"""Does a learned world model find the corrections the simulator finds, on the same branches?

``bench/world_model_kstep.py`` measures a model on recorded episodes; this measures it in
the search itself. From states the base policy visits in episodes it *fails* (where the
search has something to correct), the reasoner's horizon search runs twice per root with
the same prior, value, rollout policy and root children (their correction streams are
keyed by the root, never by the model; checked): once in the simulator (exact branches),
once in the learned world model. With ``value_weight`` below 1 a child scoring 1 is one
whose branch reached success (the simulator's real success, or the model's success head;
with ``success_margin`` m, a child scoring at least 1 - m),
so per task, over the roots' k children:

* ``real`` / ``said``: the share of children whose branch reaches success in the
  simulator / in the model;
* ``recall`` / ``precision``: of the model's "this child reaches success" against the
  simulator's;
* ``sim fixes``: the share of roots where the simulator's search takes a correction
  (a child other than the proposal's, child 0); ``found``: of those, the share where the
  model's search takes one too, and ``same`` where it takes one the simulator's branch
  reaches success with; ``said fix`` / ``said 0``: of the simulator's corrections, the
  share where the model says the simulator's chosen child / the proposal's child reaches
  success (a fix the model misses either never reaches success in it, or reaches it
  without the correction too);
* ``hand 1`` / ``hand H`` / ``hand end``: the median distance (cm) between the model's
  and the simulator's hand position (state dims 0-2) after one step, at the end of the
  held correction and at the branch's last step, over the children alive in both;
  ``obj end``: the same for the first object's position (dims 4-6);
* ``wm fixes``: the share of roots where the model's search takes a correction, and
  ``false``: of those, the share whose chosen child does not reach success in the
  simulator (a correction the real world would not reward).

    python bench/world_model_branches.py --world-model W [W2 ...] \\
        --reasoner-args '{"prior": P, "base": "lerobot", "base_args": {"path": ACT},
                          "value": V, "rollout_policy": "visuomotor",
                          "rollout_policy_args": {"path": RP},
                          "horizon": {"value_weight": 0.5, "min_improvement": 0.1}}' \\
        --suite reach,drawer-close --episodes 10 --roots 48 --seed 50000
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from vlar_torchrl.envs import resolve_tasks  # noqa: E402
from vlar_torchrl.trainers.siblings import (  # noqa: E402
    SiblingRecorder,
    failed_states,
    search_roots,
)

from vlar_torchrl.components import ReasonerPolicyArgs  # noqa: E402

#: a child's leaf score at or above this is a branch that reached success (value_weight < 1
#: puts every other leaf at or below value_weight)
SUCCESS_SCORE = 1.0 - 1e-6


def success_floor(horizon) -> float:
    """The lowest score of a leaf predicted to succeed, ``1 - m (1 - p)`` at ``p = 0``
    (``success_margin`` m; 1 at m = 0), less the rounding guard."""
    return SUCCESS_SCORE - horizon.success_margin


def specs(reasoner_args: dict, world_models: list[str]):
    """The simulator's reasoner spec and one per learned world model (the same but it)."""
    sim = ReasonerPolicyArgs.from_dict({**reasoner_args, "world_model": "simulator"})
    _, horizon, _ = sim.options()
    if sim.planner_name() != "horizon" or horizon.value_weight >= 1.0:
        raise ValueError(
            "this compares the horizon search's leaves that reach success, which score 1 "
            "only with horizon.value_weight < 1: pass e.g. "
            '{"horizon": {"value_weight": 0.5}} in --reasoner-args'
        )
    if horizon.success_margin >= 1.0 - horizon.value_weight:
        raise ValueError(
            f"horizon.success_margin {horizon.success_margin} must stay below 1 - value_weight "
            f"({1.0 - horizon.value_weight}) so that a predicted success outscores every value"
        )
    if horizon.num_expansions != 1:
        raise ValueError(f"horizon.num_expansions must be 1, got {horizon.num_expansions}")
    learned = [
        ReasonerPolicyArgs.from_dict({**reasoner_args, "world_model": w}).to_spec()
        for w in world_models
    ]
    return sim.to_spec(), learned


def state_errors(sim: SiblingRecorder, learned: SiblingRecorder, hold: int) -> dict:
    """Per branch alive in both at the step, the distances (cm) of the hand (dims 0-2)
    after the first step, at step ``hold - 1`` and at the last step, and of the first
    object (dims 4-6) at the last step, as lists."""
    out = {}
    steps = (("hand_1", 0), ("hand_h", hold - 1), ("hand_end", -1))
    for name, t, dims in ((name, t, slice(0, 3)) for name, t in steps):
        d = (sim.states[:, t, dims] - learned.states[:, t, dims]).norm(dim=-1) * 100
        out[name] = d[torch.isfinite(d)].tolist()
    d = (sim.states[:, -1, 4:7] - learned.states[:, -1, 4:7]).norm(dim=-1) * 100
    out["obj_end"] = d[torch.isfinite(d)].tolist()
    return out


def compare(sim, learned, floor: float = SUCCESS_SCORE) -> dict:
    """Counts over the roots of two searches from the same roots (see the docstring); a
    child whose score reaches ``floor`` reached success (``1 - success_margin``, less a
    rounding guard: the lowest a predicted success scores)."""
    if not torch.equal(sim.get("child_correction"), learned.get("child_correction")):
        raise RuntimeError("the two searches expanded different root children")
    ok = ~(sim.get("fallback") | learned.get("fallback"))
    real = sim.get("child_value")[ok] >= floor
    said = learned.get("child_value")[ok] >= floor
    c_sim, c_wm = sim.get("chosen")[ok], learned.get("chosen")[ok]
    rows = torch.arange(c_sim.numel())
    sim_fix, wm_fix = c_sim > 0, c_wm > 0
    wm_choice_real = real[rows, c_wm.clamp(min=0)]
    said_sim_choice = said[rows, c_sim.clamp(min=0)]
    return {
        "roots": int(ok.sum()),
        "children": real.numel(),
        "real": int(real.sum()),
        "said": int(said.sum()),
        "both": int((real & said).sum()),
        "sim_fixes": int(sim_fix.sum()),
        "found": int((sim_fix & wm_fix).sum()),
        "same": int((sim_fix & wm_fix & wm_choice_real).sum()),
        "said_fix": int((sim_fix & said_sim_choice).sum()),
        "said_0": int((sim_fix & said[:, 0]).sum()),
        "wm_fixes": int(wm_fix.sum()),
        "false": int((wm_fix & ~wm_choice_real).sum()),
    }


def measure_task(
    task: str,
    sim_spec,
    learned_specs: list,
    *,
    episodes: int,
    roots: int,
    roots_per_search: int,
    max_steps: int,
    seed: int,
) -> list[dict] | None:
    """The counts of :func:`compare` and :func:`state_errors` of each learned spec against
    the simulator's on ``task``, summed over up to ``roots`` states of the base's failed
    episodes (``episodes`` layouts from ``seed``); ``None`` when every episode succeeded."""
    env, states = failed_states(
        task, episodes, roots, max_steps, seed, sim_spec, also=tuple(learned_specs)
    )
    if states is None:
        env.close()
        return None
    horizon = sim_spec.planner.horizon
    steps, k = horizon.horizon + horizon.continuation, horizon.num_children
    sim = sim_spec.build(task, env)
    models = [spec.build(task, env) for spec in learned_specs]
    traces = [SiblingRecorder() for _ in range(len(models) + 1)]
    for reasoner, trace in zip([sim, *models], traces):
        reasoner.planner.trace = trace
    dim = states.get(("observation", "state")).shape[-1]
    counts = [{} for _ in models]
    for batch in states.split(roots_per_search):
        for trace in traces:
            trace.start(batch.shape[0] * k, steps, dim)
        reference = search_roots(batch, sim)
        for total, model, trace in zip(counts, models, traces[1:]):
            c = compare(reference, search_roots(batch, model), success_floor(horizon))
            c.update(state_errors(traces[0], trace, horizon.horizon))
            _add(total, c)
    env.close()
    return counts


def _add(total: dict, counts: dict) -> None:
    """Adds ``counts`` (numbers, or lists that are concatenated) into ``total``."""
    for key, value in counts.items():
        total[key] = total.get(key, [] if isinstance(value, list) else 0) + value


def _median(x: list) -> float:
    return float(torch.tensor(x).median()) if x else float("nan")


def _ratio(a: int, b: int) -> float:
    return a / b if b else float("nan")


COLUMNS = ["roots", "real", "said", "recall", "precision", "sim fixes", "found", "same"]
COLUMNS += ["said fix", "said 0", "hand 1", "hand H", "hand end", "obj end", "wm fixes"]
COLUMNS += ["false"]


def row(c: dict) -> dict:
    """The printed shares of the counts ``c`` of :func:`compare`."""
    return {
        "roots": c["roots"],
        "real": _ratio(c["real"], c["children"]),
        "said": _ratio(c["said"], c["children"]),
        "recall": _ratio(c["both"], c["real"]),
        "precision": _ratio(c["both"], c["said"]),
        "sim fixes": _ratio(c["sim_fixes"], c["roots"]),
        "found": _ratio(c["found"], c["sim_fixes"]),
        "same": _ratio(c["same"], c["sim_fixes"]),
        "said fix": _ratio(c["said_fix"], c["sim_fixes"]),
        "said 0": _ratio(c["said_0"], c["sim_fixes"]),
        "hand 1": _median(c["hand_1"]),
        "hand H": _median(c["hand_h"]),
        "hand end": _median(c["hand_end"]),
        "obj end": _median(c["obj_end"]),
        "wm fixes": _ratio(c["wm_fixes"], c["roots"]),
        "false": _ratio(c["false"], c["wm_fixes"]),
    }


def _print_table(rows: dict, first: str) -> None:
    print(f"{first:28} " + " ".join(f"{c:>10}" for c in COLUMNS))
    for name, r in rows.items():
        print(f"{name:28} " + " ".join(f"{r[c]:10.3g}" for c in COLUMNS))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world-model", nargs="+", required=True, help="learned models' folders")
    parser.add_argument(
        "--reasoner-args", required=True, help="the reasoner's options (JSON), world model aside"
    )
    parser.add_argument("--suite", default="mw-dev")
    parser.add_argument("--episodes", type=int, default=10, help="base episodes per task")
    parser.add_argument("--roots", type=int, default=48, help="roots per task")
    parser.add_argument("--roots-per-search", type=int, default=16)
    parser.add_argument("--max-steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=50_000)
    parser.add_argument("--json", default=None, help="also write the counts here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sim_spec, learned_specs = specs(json.loads(args.reasoner_args), args.world_model)
    counts = {w: {} for w in args.world_model}
    for task in resolve_tasks(args.suite):
        per_model = measure_task(
            task,
            sim_spec,
            learned_specs,
            episodes=args.episodes,
            roots=args.roots,
            roots_per_search=args.roots_per_search,
            max_steps=args.max_steps,
            seed=args.seed,
        )
        if per_model is None:
            print(f"[{task}] every base episode succeeded")
            continue
        for w, c in zip(args.world_model, per_model):
            counts[w][task] = c
        print(f"[{task}] {c['roots']} roots searched", flush=True)
    for w in args.world_model:
        print(f"\n{w} against the simulator, same roots and children:")
        rows = {task: row(c) for task, c in counts[w].items()}
        overall = {}
        for c in counts[w].values():
            _add(overall, c)
        rows["overall"] = row(overall)
        _print_table(rows, "task")
    if args.json:
        with open(args.json, "x") as f:
            json.dump(counts, f, indent=1)


if __name__ == "__main__":
    main()
