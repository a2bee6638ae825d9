"""The paper's ablations (its Figs. 5 and 6) on our benchmark: one setting varied at a time.

Each ablation evaluates the reasoner around one base policy on the same layouts, once per
value of its setting, every other option held at the defaults of Algorithm 1's search
(docs/algorithm.md, "Open choices and their defaults"), and writes a ``vlar report`` of
its runs (success per task with 95% intervals, paired outcomes against the first run,
and, since the runs differ in one setting, a line plot and a task x setting heat-map:
the paper's Fig. 5 for alpha):

* ``alpha``: injection strength in {1.0, 0.8, 0.6, 0.4, 0.2};
* ``sampling``: the KDE's Top-k (eq. 2) against Gaussian noise around the node's action,
  the same k = 8 children and depth 3;
* ``search-form``: Algorithm 1's descent against standard MCTS (simulations from the
  root), the same number of world-model steps;
* ``depth``: depth in {1, 2, 3, 5} at k = 8; ``children``: k in {2, 4, 8, 16} at depth 3;
* ``sparse``: search at every m-th step, m in {1, 2, 4, 8}; the table adds the time the
  search costs per executed step (search time over all steps / steps).

The base policy alone runs on the same layouts too (``--out/runs/base``), and a second
report (``--out/ABLATION/report-vs-base``) pairs every setting against it: the episodes
each setting fixed or broke, with a sign test; the printed table and ``ablation.json``
carry those counts.

Runs go to ``--out/runs/SETTING``, named by what differs from the defaults
(``default``, ``alpha-0.8``, ``k-16``...), so a setting two ablations share (alpha 0.6,
KDE sampling, k = 8 and depth 3 are all ``default``) runs once; reports go to
``--out/ABLATION/report``. The same command resumes the runs, or extends them with more
``--episodes``.

    python bench/ablations.py --prior runs/main/prior --ablation alpha
        [--tasks reach,push,pick-place,peg-insert-side] [--episodes 20]
        [--base drifting-expert --base-args '{}'] [--world-model simulator --value oracle]
        [--backend process --workers 2] [--out bench_runs/ablations]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from peers import add_setting_arguments, reasoner_options, run_setting  # noqa: E402  (bench/ is the script's folder)

from vlar_torchrl.evaluation.report import ReportConfig, write_report
from vlar_torchrl.search import MCTSConfig

ABLATIONS = {
    "alpha": [(f"alpha-{a}", {"alpha": a}) for a in (1.0, 0.8, 0.6, 0.4, 0.2)],
    "sampling": [
        ("kde-top-k", {"proposal": "kde"}),
        ("gaussian", {"proposal": "gaussian"}),
    ],
    "search-form": [
        ("descent", {"search": {"mode": "descent"}}),
        ("standard", {"search": {"mode": "standard"}}),
    ],
    "depth": [(f"depth-{d}", {"search": {"max_depth": d}}) for d in (1, 2, 3, 5)],
    "children": [(f"k-{k}", {"search": {"num_children": k}}) for k in (2, 4, 8, 16)],
    "sparse": [(f"every-{m}", {"search_every": m}) for m in (1, 2, 4, 8)],
}


def _canonical(options: dict, common: dict, alpha: float) -> tuple[str, dict]:
    """The run folder's name (what differs from the defaults) and the policy options, in
    one order whatever the ablation, so equal settings give equal options."""
    defaults = MCTSConfig()
    search = {k: v for k, v in (options.get("search") or {}).items() if getattr(defaults, k) != v}
    a = options.get("alpha", alpha)
    proposal = options.get("proposal", "kde")
    every = options.get("search_every", 1)
    full = {**common, "planner": "paper", "alpha": a, "proposal": proposal}
    if every != 1:
        full["search_every"] = every
    if search:
        full["search"] = search
    short = {"num_children": "k", "max_depth": "depth", "mode": "mode"}
    parts = [f"alpha-{a}"] if a != alpha else []
    parts += [f"proposal-{proposal}"] if proposal != "kde" else []
    parts += [f"every-{every}"] if every != 1 else []
    parts += [f"{short.get(k, k)}-{v}" for k, v in sorted(search.items())]
    return "_".join(parts) or "default", full


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ablation", required=True, choices=sorted(ABLATIONS))
    add_setting_arguments(parser, episodes=20)
    parser.add_argument("--out", default="bench_runs/ablations")
    args = parser.parse_args()
    root = Path(args.out) / args.ablation
    runs = Path(args.out) / "runs"
    common = {**reasoner_options(args), "proposal_std": args.noise}
    models = f"world model {args.world_model}, value {args.value}"
    print(
        f"ablation {args.ablation}: {args.episodes} episodes per task of {args.tasks} "
        f"(layout seeds {args.seed}...), base {args.base}, {models}, "
        f"{args.backend} backend x {args.workers}",
        flush=True,
    )
    # the base alone on the same layouts: what each setting fixed or broke
    base_row = run_setting(runs / "base", args.base, json.loads(args.base_args), args)
    rows, folders = [], []
    for name, options in ABLATIONS[args.ablation]:
        folder, full = _canonical(options, common, args.alpha)
        row = run_setting(runs / folder, "reasoner", full, args)
        rows.append({"setting": name, "run": folder, **row})
        folders.append(runs / folder)
    names = [name for name, _ in ABLATIONS[args.ablation]]
    report = write_report(
        ReportConfig(
            runs=folders,
            out=root / "report",
            names=names,
            title=f"Ablation: {args.ablation}",
            overwrite=True,
        )
    )
    # a second report with the base alone as the baseline: its paired outcomes are what
    # each setting fixed or broke (the first keeps one varying setting, for its sweep)
    against_base = write_report(
        ReportConfig(
            runs=[runs / "base", *folders],
            out=root / "report-vs-base",
            names=["base alone", *names],
            title=f"Ablation: {args.ablation}, against the base alone",
            overwrite=True,
        )
    )
    paired = against_base["data"]["paired"]
    for r in rows:
        # no "overall" when the runs cannot be paired (the reason is in "note")
        r["against_base"] = paired[r["setting"]].get("overall", paired[r["setting"]])
    lo, hi = base_row["ci95"]
    lines = [
        f"base alone ({args.base}): {100 * base_row['success_rate']:.1f}% "
        f"[{100 * lo:.0f}, {100 * hi:.0f}] ({base_row['successes']}/{base_row['episodes']})",
        "| setting | run | success (95% CI, successes/episodes) | fixed / broken vs base (p) "
        "| search ms (mean / p95) | search ms per step |",
        "|---|---|---|---:|---:|---:|",
    ]
    for r in rows:
        lo, hi = r["ci95"]
        per_step = 1000 * r["latency_mean_s"] * r["searches"] / r["steps"]
        pair = r["against_base"]
        vs_base = f"{pair['fixed']} / {pair['broken']} ({pair['p']:.3g})" if "p" in pair else "-"
        lines.append(
            f"| {r['setting']} | {r['run']} | "
            f"{100 * r['success_rate']:.1f}% [{100 * lo:.0f}, {100 * hi:.0f}] "
            f"({r['successes']}/{r['episodes']}) | {vs_base} | {1000 * r['latency_mean_s']:.0f} / "
            f"{1000 * r['latency_p95_s']:.0f} | {per_step:.0f} |"
        )
    print("\n".join(lines))
    (root / "ablation.json").write_text(json.dumps({"base": base_row, "settings": rows}, indent=2))
    print(f"reports: {report['report']}, {against_base['report']}")


if __name__ == "__main__":
    main()
