"""The horizon search against its base policy and the paper's Algorithm 1, paired by layout.

Evaluates, on the same layouts, the base policy alone, the reasoner with its default
search (the horizon search: corrections held for H closed-loop steps of the base, leaves
continued R steps by the base, docs/algorithm.md) and the reasoner with the ``paper``
preset (Algorithm 1 as written: one control step per edge, KDE Top-k children), all with
the same world model and value, each preset at its alpha (0 for the horizon search,
whose correction scales already set its step away from the base; the paper's 0.6 for
Algorithm 1; ``--alpha`` sets both). ``--ablation`` instead varies one option of the
horizon search at a time (the rest at its defaults):

* ``alpha``: eq. 1's injection strength in {1.0, 0.8, 0.6, 0.4, 0.2, 0.0};
* ``horizon``: H in {4, 8, 16} control steps per edge (and between decisions);
* ``continuation``: R in {0, 8, 16, 24, 56} steps of the base after each new child;
* ``depth``: (expansions, depth) in {(1, 1), (2, 2), (4, 2)};
* ``candidates``: seeded directions of norm 0.5, and of norms 0.25 / 0.5 / 1.0;
* ``sparse``: the search at every m-th decision, m in {1, 2, 4}.

Prints, per run: success (95% Wilson interval, successes / episodes), what it fixed and
broke against the base alone (sign test), world-model steps per executed control step
(the budget: ``num_expansions * k * (H + R) / H`` for the horizon search, ``k * depth``
for the paper's), the executed change (mean L2 between the executed action and the base
policy's) and the root Q spread; writes ``table.json`` and a ``vlar report`` pairing every
run against the base (``--out/NAME/report``). Runs are ``vlar eval`` folders under
``--out/runs``, named by what differs from the defaults: the same command resumes them.

    python bench/search_table.py --prior runs/main/prior [--ablation alpha]
        [--tasks reach,push,pick-place,peg-insert-side] [--episodes 20] [--seed 1000]
        [--alpha A] [--base drifting-expert] [--backend process --workers 2]
        [--out bench_runs/search-table]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from peers import (  # noqa: E402  (bench/ is the script's folder)
    add_setting_arguments,
    explicit,
    reasoner_options,
    run_setting,
)

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from vlar_torchrl.evaluation.inspect_run import inspect_mcap  # noqa: E402
from vlar_torchrl.evaluation.report import ReportConfig, write_report  # noqa: E402
from vlar_torchrl.search import MCTSConfig  # noqa: E402
from vlar_torchrl.search.horizon import HorizonConfig  # noqa: E402

ABLATIONS = {
    "alpha": [(f"alpha-{a}", {"alpha": a}) for a in (1.0, 0.8, 0.6, 0.4, 0.2, 0.0)],
    "horizon": [(f"H-{h}", {"horizon": {"horizon": h}}) for h in (4, 8, 16)],
    "continuation": [(f"R-{r}", {"horizon": {"continuation": r}}) for r in (0, 8, 16, 24, 56)],
    "depth": [
        (f"expansions-{e}_depth-{d}", {"horizon": {"num_expansions": e, "max_depth": d}})
        for e, d in ((1, 1), (2, 2), (4, 2))
    ],
    "candidates": [
        ("directions", {}),
        ("directions-3-scales", {"horizon": {"scales": [0.25, 0.5, 1.0]}}),
    ],
    "sparse": [(f"every-{m}", {"search_every": m}) for m in (1, 2, 4)],
}


#: the horizon search's default until 2026-12-17 (64 world-model steps per executed step)
PREVIOUS = (
    "2 expansions, R 24",
    {"horizon": {"num_expansions": 2, "max_depth": 2, "continuation": 24}},
)


def select_settings(settings: list, names: list[str]) -> list:
    """The settings named in ``names``, in the ablation's order; an unknown name is refused."""
    known = [name for name, _ in settings]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SystemExit(f"--settings: unknown setting(s) {unknown}; this ablation has {known}")
    return [s for s in settings if s[0] in names]


def horizon_budget(options: dict) -> float:
    """World-model steps per executed control step of a horizon search's options."""
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in options.items()}
    config = HorizonConfig(**fields)
    return config.world_model_steps_per_decision / config.horizon


def run_name(options: dict, alpha: float) -> str:
    """A run's folder: what its options change from the defaults (``default`` if nothing)."""
    defaults = HorizonConfig()
    parts = [f"alpha-{options['alpha']}"] if options.get("alpha", alpha) != alpha else []
    if options.get("search_every", 1) != 1:
        parts.append(f"every-{options['search_every']}")
    for key, value in sorted((options.get("horizon") or {}).items()):
        default = getattr(defaults, key)
        if (tuple(value) if isinstance(value, list) else value) != default:
            text = "-".join(map(str, value)) if isinstance(value, (list, tuple)) else value
            parts.append(f"{key}-{text}")
    return "_".join(parts) or "default"


def _row(name: str, run: str, result: dict, budget: float, folder: Path) -> dict:
    search = inspect_mcap(folder).get("search") or {}
    return {
        "setting": name,
        "run": run,
        **result,
        "world_model_steps_per_step": budget,
        "executed_change": search.get("mean_action_change"),
        "q_spread": search.get("mean_q_spread"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ablation", choices=sorted(ABLATIONS), default=None)
    parser.add_argument(
        "--settings",
        default=None,
        help="comma-separated setting names of the ablation to run (default: all of them)",
    )
    add_setting_arguments(parser, episodes=20)
    parser.add_argument("--out", default="bench_runs/search-table")
    parser.set_defaults(alpha=None)
    args = parser.parse_args()
    runs = Path(args.out) / "runs"
    common = {k: v for k, v in reasoner_options(args).items() if k != "alpha"}
    # each preset at its own alpha unless --alpha: 0 for the horizon search (its
    # corrections' scale is the step away from the base), the paper's 0.6 for Algorithm 1
    horizon_alpha = 0.0 if args.alpha is None else args.alpha
    paper_alpha = 0.6 if args.alpha is None else args.alpha
    print(
        f"{args.ablation or 'search table'}: {args.episodes} episodes per task of "
        f"{args.tasks} (layout seeds {args.seed}...), base {args.base}, world model "
        f"{args.world_model}, value {args.value}, alpha {horizon_alpha} (paper {paper_alpha}), "
        f"{args.backend} backend x {args.workers}",
        flush=True,
    )
    base = run_setting(runs / "base", args.base, json.loads(args.base_args), args)
    print(f"  base: {base['successes']}/{base['episodes']}", flush=True)
    settings = ABLATIONS.get(args.ablation) or [("default", {}), ("paper", None), PREVIOUS]
    if args.settings:
        settings = select_settings(settings, args.settings.split(","))
    rows = []
    for name, options in settings:
        if options is None:  # the paper's Algorithm 1 at its defaults
            folder, full = "paper", {**common, "planner": "paper", "alpha": paper_alpha}
            defaults = MCTSConfig()
            budget = float(defaults.num_children * defaults.max_depth)
        else:
            folder = run_name(options, horizon_alpha)
            # the options as the run stores them: a value equal to its default is not
            # named, so a setting at the defaults is the default run itself
            full = {**common, "planner": "horizon", "alpha": horizon_alpha, **explicit(options)}
            budget = horizon_budget(options.get("horizon") or {})
            budget /= options.get("search_every", 1)
        result = run_setting(runs / folder, "reasoner", full, args)
        rows.append(_row(name, folder, result, budget, runs / folder))
        print(f"  {name}: {result['successes']}/{result['episodes']}", flush=True)
    root = Path(args.out) / (args.ablation or "table")
    report = write_report(
        ReportConfig(
            runs=[runs / "base", *[runs / r["run"] for r in rows]],
            out=root / "report",
            names=["base alone", *[r["setting"] for r in rows]],
            title=f"Horizon search: {args.ablation or 'against the base and the paper preset'}",
            overwrite=True,
        )
    )
    paired = report["data"]["paired"]
    for r in rows:
        r["against_base"] = paired[r["setting"]].get("overall", paired[r["setting"]])
    print(_table(base, rows, args.base))
    (root / "table.json").write_text(json.dumps({"base": base, "settings": rows}, indent=2))
    print(f"report: {report['report']}")


def _cell(row: dict) -> str:
    lo, hi = row["ci95"]
    return (
        f"{100 * row['success_rate']:.1f}% [{100 * lo:.0f}, {100 * hi:.0f}] "
        f"({row['successes']}/{row['episodes']})"
    )


def _table(base: dict, rows: list[dict], base_name: str) -> str:
    lines = [
        f"base alone ({base_name}): {_cell(base)}",
        "| setting | run | success (95% CI, s/e) | fixed / broken vs base (p) | WM steps "
        "per step | executed change | root Q spread | search ms (mean / p95) |",
        "|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        pair = r["against_base"]
        vs = f"{pair['fixed']} / {pair['broken']} ({pair['p']:.3g})" if "p" in pair else "-"
        fmt = lambda x, f: "-" if x is None else format(x, f)  # noqa: E731
        ms = (
            "-"
            if r["latency_mean_s"] is None
            else f"{1000 * r['latency_mean_s']:.0f} / {1000 * r['latency_p95_s']:.0f}"
        )
        lines.append(
            f"| {r['setting']} | {r['run']} | {_cell(r)} | {vs} | "
            f"{r['world_model_steps_per_step']:.0f} | {fmt(r['executed_change'], '.3f')} | "
            f"{fmt(r['q_spread'], '.4f')} | {ms} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
