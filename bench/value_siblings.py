"""Does the learned value rank the search's own children as the oracle does?

``bench/child_ranking.py`` asks this of the paper's one-step children; this asks it of the
reasoner's default search: :class:`~vlar_torchrl.search.horizon.HorizonPlanner` with the
default :class:`~vlar_torchrl.search.horizon.HorizonConfig`, the simulator world model and
the base policy acting inside it. From states the base policy visits in episodes it
*fails* (where a search has something to correct), the search runs twice per root, on
the same children: once scored by the oracle (the simulator's shaped reward), once by
the learned value. The corrections come from counter-based streams keyed by the root,
never by the value, so the root's k children are the same in both trees (checked).

Printed per task, means over roots:

* ``q rho``: Spearman between the two rankings of the root's children by their Q after
  the whole search (what the reasoner chooses by; deeper expansions may differ, since
  the selection of eq. 5 follows each tree's own values);
* ``leaf rho``: Spearman between the two leaf scores of the root's children (the very
  same imagined rollouts, scored two ways);
* ``same choice``: how often both searches choose the same root child;
* ``oracle spread`` / ``value spread``: the std of each value's child Q over siblings.

    python bench/value_siblings.py --value runs/value runs/value-outcome --suite mw-dev \\
        --episodes 8 --roots 32
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, replace

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from vlar_torchrl.envs import resolve_tasks  # noqa: E402
from vlar_torchrl.trainers import siblings  # noqa: E402

from vlar_torchrl.components import (  # noqa: E402
    BasePolicySpec,
    OracleValueSpec,
    ProgressValueSpec,
    ReasonerSpec,
    SimulatorWorldModelSpec,
)
from vlar_torchrl.components.planner import HorizonPlannerSpec  # noqa: E402
from vlar_torchrl.evaluation.stats import rank_correlation  # noqa: E402
from vlar_torchrl.policies.registry import reads_frames  # noqa: E402
from vlar_torchrl.search.horizon import HorizonConfig  # noqa: E402


@dataclass
class SiblingSetup:
    """What :func:`measure` runs: the base policy and the search of the reasoner.

    Attributes:
        values: the learned values' folders (``vlar train value``), each compared with
            the oracle on the same roots (the oracle's search runs once).
        policy: the base policy (a registered name or ``module:factory``).
        policy_args: its factory's options.
        horizon: the search's options (default: the reasoner's).
        episodes: base-policy episodes run per task to find failed ones (one layout each).
        roots: states searched per task, drawn among the failed episodes' frames.
        max_steps: length of those episodes.
        seed: the episodes' layouts start here; it also draws the roots.
    """

    values: tuple[str, ...]
    policy: str = "drifting-expert"
    policy_args: dict | None = None
    horizon: HorizonConfig | None = None
    episodes: int = 8
    roots: int = 32
    max_steps: int = 200
    seed: int = 40_000

    def specs(self) -> tuple[ReasonerSpec, list[ReasonerSpec]]:
        """The oracle's reasoner and those of the learned values: the same but the value."""
        base = BasePolicySpec(self.policy, dict(self.policy_args or {}))
        planner = HorizonPlannerSpec(horizon=self.horizon or HorizonConfig())
        oracle = ReasonerSpec(base=base, value=OracleValueSpec(), planner=planner)
        learned = [
            replace(
                oracle,
                world_model=SimulatorWorldModelSpec(imagine_frames=reads_frames(path)),
                value=ProgressValueSpec(path),
            )
            for path in self.values
        ]
        return oracle, learned


def failed_states(task: str, setup: SiblingSetup, spec: ReasonerSpec):
    """``(env, roots)``: up to ``setup.roots`` live states of the base policy's failed
    episodes (:func:`vlar_torchrl.trainers.siblings.failed_states`)."""
    return siblings.failed_states(
        task, setup.episodes, setup.roots, setup.max_steps, setup.seed, spec
    )


#: the reasoner's planner from the roots, children keyed by (episode seed, step)
search = siblings.search_roots


def compare(oracle, learned) -> dict:
    """Per-root tensors ``[B]`` of two searches' statistics: ``q_rho``, ``leaf_rho``,
    ``same_choice``, ``oracle_spread``, ``value_spread`` and ``searched`` (no fallback in
    either); raises if the two trees' root children differ."""
    if not torch.equal(oracle.get("child_correction"), learned.get("child_correction")):
        raise RuntimeError("the two searches expanded different root children")
    q_o, q_l = oracle.get("child_q").float(), learned.get("child_q").float()
    return {
        "q_rho": rank_correlation(q_l, q_o),
        "leaf_rho": rank_correlation(learned.get("child_value"), oracle.get("child_value")),
        "same_choice": (oracle.get("chosen") == learned.get("chosen")).double(),
        "oracle_spread": q_o.std(-1).double(),
        "value_spread": q_l.std(-1).double(),
        "searched": ~(oracle.get("fallback") | learned.get("fallback")),
    }


def sibling_ranking(roots, oracle_reasoner, learned_reasoner) -> dict:
    """Both searches from the ``[B]`` ``roots``, compared (:func:`search`, :func:`compare`)."""
    return compare(search(roots, oracle_reasoner), search(roots, learned_reasoner))


def _nanmean(x: torch.Tensor) -> float:
    ok = torch.isfinite(x)
    return float(x[ok].mean()) if ok.any() else float("nan")


def measure(task: str, setup: SiblingSetup) -> dict:
    """``{value folder: row}`` for ``task``: means over its roots (see the module
    docstring), on the same roots and the same oracle search for every value."""
    oracle_spec, learned_specs = setup.specs()
    env, roots = failed_states(task, setup, oracle_spec)
    if roots is None:
        env.close()
        return {path: {"roots": 0} for path in setup.values}
    reference = search(roots, oracle_spec.build(task, env))
    rows = {}
    for path, spec in zip(setup.values, learned_specs):
        out = compare(reference, search(roots, spec.build(task, env)))
        ok = out.pop("searched")
        rows[path] = {"roots": int(ok.sum()), **{k: _nanmean(x[ok]) for k, x in out.items()}}
    env.close()
    return rows


COLUMNS = ["roots", "q_rho", "leaf_rho", "same_choice", "oracle_spread", "value_spread"]


def _print_table(rows: dict, first: str) -> None:
    print(f"{first:28} " + " ".join(f"{c:>13}" for c in COLUMNS))
    for name, row in rows.items():
        print(f"{name:28} " + " ".join(f"{row.get(c, float('nan')):13.3g}" for c in COLUMNS))


def _mean_row(rows: dict) -> dict:
    """The means over all roots of the tasks' rows (NaN cells left out)."""
    weights = {t: r["roots"] for t, r in rows.items() if r["roots"]}
    out = {"roots": sum(weights.values())}
    for c in COLUMNS[1:]:
        ok = {t: w for t, w in weights.items() if rows[t][c] == rows[t][c]}  # not NaN
        total = sum(ok.values())
        out[c] = sum(rows[t][c] * w for t, w in ok.items()) / total if total else float("nan")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--value", nargs="+", required=True, help="learned values' folders")
    parser.add_argument("--policy", default="drifting-expert")
    parser.add_argument("--policy-args", default="{}", help="a JSON object")
    parser.add_argument("--horizon", default="{}", help="HorizonConfig options, JSON")
    parser.add_argument("--suite", default="mw-dev")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--roots", type=int, default=32)
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--seed", type=int, default=40_000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    setup = SiblingSetup(
        values=tuple(args.value),
        policy=args.policy,
        policy_args=json.loads(args.policy_args),
        horizon=HorizonConfig(**json.loads(args.horizon)),
        episodes=args.episodes,
        roots=args.roots,
        max_steps=args.max_steps,
        seed=args.seed,
    )
    per_task = {task: measure(task, setup) for task in resolve_tasks(args.suite)}
    means = {}
    for path in setup.values:
        rows = {task: per_task[task][path] for task in per_task}
        print(f"\n{path} vs the oracle, same root children:")
        _print_table(rows, "task")
        means[path] = _mean_row(rows)
    print("\nmean over roots:")
    _print_table(means, "value")


if __name__ == "__main__":
    main()
