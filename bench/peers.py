"""The reasoner's MCTS against best-of-N, CEM and MPPI at equal world-model steps.

For each budget B of world-model steps per executed control step (default 8, 24, 64; a
tree edge of H steps counts H, each step of a leaf's continuation counts one) and each
planner, evaluates the same base policy, wrapped with the same world model and value and
blended by the same alpha, on the same layouts, with ``vlar eval``'s runner:

* ``horizon``: the reasoner's default search, corrections held for H = 8 closed-loop
  steps of the base, each new child continued R steps by the base, one decision every
  H steps: (expansions, k, R) = (1, 4, 8) at 8, (1, 8, 16) at 24, (2, 8, 24) at 64;
* ``paper``: the ``paper`` preset, Algorithm 1's descent, k = 8 KDE Top-k children per
  expansion (``--prior``), depth B / 8;
* ``best-of-n``: depth 1, N = B children: the proposal plus B - 1 Gaussian perturbations
  of it (``--noise``), the best by value (the idea of V-GPS and RoboMonkey);
* ``cem`` and ``mppi``: TorchRL's ``CEMPlanner`` and ``MPPIPlanner``, horizon 2, elite 2,
  candidates x iterations = B / 2 (8: 4 x 1, 24: 4 x 3, 64: 8 x 4), warm-started at the
  VLA's action (offsets of sigma ``--noise``), reward = change in value.

Prints success per planner and budget (95% Wilson interval, successes / episodes) and
the decision latency (mean and p95 of the logged search time), writes ``peers.json`` and
``peers.png`` (success against world-model steps) into ``--out``. Each run is its own
``vlar eval`` folder under ``--out``: run the same command again to resume, or with more
``--episodes`` to extend.

    python bench/peers.py --prior runs/main/prior [--tasks reach,push,pick-place,peg-insert-side]
        [--episodes 10] [--budgets 8,24,64] [--base drifting-expert --base-args '{}']
        [--world-model simulator --value oracle] [--backend process --workers 2]
        [--out bench_runs/peers]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from vlar_torchrl.envs import MetaWorldConfig  # noqa: E402

from vlar_torchrl.evaluation import EvalConfig, evaluate, read_episodes  # noqa: E402
from vlar_torchrl.evaluation.inspect_run import inspect_mcap  # noqa: E402
from vlar_torchrl.search.horizon import HorizonConfig  # noqa: E402

PLANNERS = ("horizon", "paper", "best-of-n", "cem", "mppi")
#: the horizon search at B world-model steps per executed control step: (expansions, k,
#: H, R), B = expansions * k * (H + R) / H; 24 is its default
HORIZON_SHAPES = {8: (1, 4, 8, 8), 24: (1, 8, 8, 16), 64: (2, 8, 8, 24)}
MPC_SHAPES = {8: (4, 1), 24: (4, 3), 64: (8, 4)}  # budget: (candidates, iterations), H = 2


def explicit(options: dict) -> dict:
    """``options`` without the ``horizon`` fields that equal :class:`HorizonConfig`'s
    defaults (and without ``horizon`` when none is left): a run names only what differs,
    so a setting at the defaults is the default run."""
    defaults = HorizonConfig()
    horizon = {
        key: value
        for key, value in (options.get("horizon") or {}).items()
        if (tuple(value) if isinstance(value, list) else value) != getattr(defaults, key)
    }
    rest = {k: v for k, v in options.items() if k != "horizon"}
    return {**rest, **({"horizon": horizon} if horizon else {})}


def planner_options(planner: str, budget: int, noise: float) -> dict:
    """The ``reasoner`` policy options of one planner at ``budget`` world-model steps per
    executed control step (an edge of H steps counts H, a continuation step counts one)."""
    if planner == "horizon":
        if budget not in HORIZON_SHAPES:
            raise ValueError(f"horizon budgets are {sorted(HORIZON_SHAPES)}, got {budget}")
        expansions, k, h, r = HORIZON_SHAPES[budget]
        shape = {
            "num_expansions": expansions,
            "max_depth": expansions,
            "num_children": k,
            "horizon": h,
            "continuation": r,
        }
        # only what differs from the defaults: at its default budget the run is the
        # reasoner's default search, the same run as bench/search_table.py's default row
        return {"planner": "horizon", **explicit({"horizon": shape})}
    if planner == "paper":
        if budget % 8:
            raise ValueError(f"paper runs k = 8 children per level: budget {budget} is no multiple")
        return {"planner": "paper", "search": {"num_children": 8, "max_depth": budget // 8}}
    if planner == "best-of-n":
        search = {"num_samples": budget, "num_children": budget, "max_depth": 1}
        return {"planner": "paper", "proposal": "gaussian", "proposal_std": noise, "search": search}
    if budget not in MPC_SHAPES:
        raise ValueError(f"{planner} budgets are {sorted(MPC_SHAPES)}, got {budget}")
    candidates, iterations = MPC_SHAPES[budget]
    mpc = {
        "planning_horizon": 2,
        "num_candidates": candidates,
        "optim_steps": iterations,
        "top_k": 2,
        "action_scale": noise,
    }
    return {"planner": planner, "mpc": mpc}


def add_setting_arguments(parser: argparse.ArgumentParser, episodes: int) -> None:
    """The options every comparison here shares: layouts, base policy, models, backend."""
    parser.add_argument("--prior", required=True, help="KDE prior folder or LeRobot dataset")
    parser.add_argument("--tasks", default="reach,push,pick-place,peg-insert-side")
    parser.add_argument("--episodes", type=int, default=episodes, help="episodes per task")
    parser.add_argument("--base", default="drifting-expert")
    parser.add_argument("--base-args", default="{}")
    parser.add_argument("--world-model", default="simulator")
    parser.add_argument("--value", default="oracle")
    parser.add_argument("--alpha", type=float, default=0.6)
    parser.add_argument("--noise", type=float, default=0.2, help="sigma of the perturbations")
    parser.add_argument("--max-steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--backend", default="process")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--render", action="store_true", help="a base policy that sees images")


def reasoner_options(args) -> dict:
    """The ``reasoner`` policy options those arguments set."""
    return {
        "prior": args.prior,
        "base": args.base,
        "base_args": json.loads(args.base_args),
        "world_model": args.world_model,
        "value": args.value,
        "alpha": args.alpha,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_setting_arguments(parser, episodes=10)
    parser.add_argument("--budgets", default="8,24,64")
    parser.add_argument("--planners", default=",".join(PLANNERS))
    parser.add_argument("--out", default="bench_runs/peers")
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ.get("VLAR_NUM_THREADS", "1")))
    root = Path(args.out)
    budgets = [int(b) for b in args.budgets.split(",")]
    planners = args.planners.split(",")
    unknown = sorted(set(planners) - set(PLANNERS))
    if unknown:
        raise SystemExit(f"unknown planners {unknown}: choose from {', '.join(PLANNERS)}")
    common = reasoner_options(args)
    print(
        f"{args.episodes} episodes per task of {args.tasks} (layout seeds {args.seed}...), "
        f"base {args.base}, world model {args.world_model}, value {args.value}, "
        f"alpha {args.alpha}, {args.backend} backend x {args.workers}",
        flush=True,
    )
    runs = [(None, 0)] + [(p, b) for b in budgets for p in planners]
    rows = []
    for planner, budget in runs:
        name = "base" if planner is None else f"{planner}-{budget}"
        policy, options = (args.base, json.loads(args.base_args))
        if planner is not None:
            policy, options = "reasoner", {**common, **planner_options(planner, budget, args.noise)}
        row = run_setting(root / name, policy, options, args)
        rows.append({"planner": planner or "base", "world_model_steps": budget, **row})
        print(f"  {name}: {_cell(rows[-1])}", flush=True)
    (root / "peers.json").write_text(json.dumps(rows, indent=2))
    print(_table(rows))
    _plot(rows, root / "peers.png")
    print(f"wrote {root / 'peers.json'} and {root / 'peers.png'}")


def run_setting(out: Path, policy: str, options: dict, args) -> dict:
    """Evaluate one setting into ``out`` (resuming what is there); its success and the
    searches' latency. ``args`` holds tasks, episodes, seed, backend, workers, max_steps
    and render."""
    cfg = EvalConfig(
        policy=policy,
        policy_args=json.dumps(options),
        suite=args.tasks,
        episodes=args.episodes,
        seed=args.seed,
        num_envs=1,
        backend=args.backend,
        workers=args.workers,
        log_images=False,
        out=out,
        env=MetaWorldConfig(render=args.render, max_steps=args.max_steps),
    )
    overall = evaluate(cfg, progress=True)["overall"]
    summary = inspect_mcap(out)
    search = summary.get("search") or {}
    times = search.get("time_s", {})
    steps = sum(e["length"] for e in read_episodes(out / "eval.mcap"))
    return {
        "successes": overall["successes"],
        "episodes": overall["episodes"],
        "success_rate": overall["success_rate"],
        "ci95": overall["ci95"],
        "errors": overall.get("errors", 0),
        "searches": search.get("searches", 0),
        "latency_mean_s": times.get("mean"),
        "latency_p95_s": times.get("p95"),
        "model_time_share": search.get("model_time_share"),
        "steps": steps,
    }


def _cell(row: dict) -> str:
    lo, hi = row["ci95"]
    text = f"{100 * row['success_rate']:.1f}% [{100 * lo:.0f}, {100 * hi:.0f}] "
    text += f"({row['successes']}/{row['episodes']})"
    if row["errors"]:
        text += f", {row['errors']} episode(s) failed with an error (see vlar inspect)"
    if row["latency_mean_s"] is not None:
        text += f", {1000 * row['latency_mean_s']:.0f} ms/decision"
    return text


def _table(rows: list[dict]) -> str:
    lines = [
        "| planner | WM steps / decision | success (95% CI, successes/episodes) | "
        "decision ms (mean / p95) |",
        "|---|---:|---|---:|",
    ]
    for r in rows:
        lo, hi = r["ci95"]
        latency = (
            "-"
            if r["latency_mean_s"] is None
            else f"{1000 * r['latency_mean_s']:.0f} / {1000 * r['latency_p95_s']:.0f}"
        )
        errors = f", errors: {r['errors']}" if r["errors"] else ""
        lines.append(
            f"| {r['planner']} | {r['world_model_steps'] or '-'} | "
            f"{100 * r['success_rate']:.1f}% [{100 * lo:.0f}, {100 * hi:.0f}] "
            f"({r['successes']}/{r['episodes']}{errors}) | {latency} |"
        )
    return "\n".join(lines)


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for planner in PLANNERS:
        mine = sorted(
            (r for r in rows if r["planner"] == planner), key=lambda r: r["world_model_steps"]
        )
        if not mine:
            continue
        x = [r["world_model_steps"] for r in mine]
        y = [100 * r["success_rate"] for r in mine]
        err = [
            [100 * (r["success_rate"] - r["ci95"][0]) for r in mine],
            [100 * (r["ci95"][1] - r["success_rate"]) for r in mine],
        ]
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=planner)
    base = [r for r in rows if r["planner"] == "base"]
    if base:
        ax.axhline(100 * base[0]["success_rate"], color="gray", ls="--", label="base")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("world-model steps per decision")
    ax.set_ylabel("success (%)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
