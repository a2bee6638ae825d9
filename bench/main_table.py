"""The main table (the paper's Table I on our benchmark): two base policies, alone and
with the reasoner on the learned and on the simulator world model.

Stages, each skipped (or resumed) when run again, all under ``--out``:

1. ``demos``: ``--demos-per-task`` scripted demonstrations of every task of ``--suite``
   (a LeRobot dataset, ``vlar collect``), shared by everything below;
2. ``act``: LeRobot's ACT trained on them by LeRobot's own trainer (``vlar train
   lerobot --policy act``, ``--act-steps``);
3. ``bc`` and ``act-eval``: the main job's pipeline (:mod:`vlar_torchrl.trainers.pipeline`)
   once per base policy, on the shared demonstrations: the behaviour-cloned visuomotor
   policy (trained there), then ACT; each fits the prior, trains the progress value and
   the state world model (on the demonstrations, its base policy's rollouts and the
   distilled rollout policy's ``--rollout-policy-episodes-per-task`` episodes and the
   scripted expert's ``--success-region-episodes-per-task`` episodes across the success
   region's boundary; then
   again with ``--search-episodes-per-task`` episodes of the reasoner searching with the
   first model, the pipeline's ``search_episodes_per_task``; 0: no second training), and
   evaluates the base policy, the reasoner on the simulator world model with the learned
   value, and the reasoner on the learned world model and value, on the same
   ``--episodes`` layouts per task (seeds ``--seed + 20000`` on), unseen in the
   demonstrations; the scripted expert is evaluated once, as the reference row;
4. ``report``: one ``vlar report`` of the seven runs (per task success with 95% Wilson
   intervals, paired outcomes against each base), and ``main_table.md`` /
   ``main_table.json``: success per task and overall for every setting.

Run the same command with more ``--episodes`` to extend every evaluation with the next
layouts (the trained parts are kept).

    python bench/main_table.py --episodes 50 [--out bench_runs/main-table]
        [--max-steps 300] [--backend process --workers 2]
        [--reasoner-args '{}'] [--oracle] [--bases bc,act] [--skip eval-reasoner,...]

``--reasoner-args`` sets the reasoner of every column (the pipeline's default: the
gated horizon search; ``'{}'``: the horizon search at its defaults);
``--simulator-continuation base`` lets the base itself, on rendered frames, continue
the simulator columns' branches in place of the distilled rollout policy; ``--oracle``
adds each base's reasoner on the simulator with the oracle value (the search's ceiling
there).
``--bases`` runs some bases only (``bc``, ``act``; ACT is trained only when it runs) and
``--skip`` leaves evaluation columns out of this run (the pipeline's ``skip``); the same
command without them adds what they left out, on the same layouts.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from vlar_torchrl.trainers.collect import CollectConfig, collect  # noqa: E402
from vlar_torchrl.trainers.lerobot_policy import TrainLeRobotConfig, train_lerobot  # noqa: E402
from vlar_torchrl.trainers.pipeline import PipelineConfig, run_pipeline  # noqa: E402

from vlar_torchrl.evaluation.report import ReportConfig, write_report  # noqa: E402
from vlar_torchrl.evaluation.stats import wilson_interval  # noqa: E402

#: (folder under --out, row label) of the table's columns, in order
SETTINGS = (
    ("bc/eval-expert", "scripted expert"),
    ("bc/eval-base", "BC"),
    ("bc/eval-reasoner-learned", "BC + reasoner (learned WM)"),
    ("bc/eval-reasoner", "BC + reasoner (simulator)"),
    ("act-eval/eval-base", "ACT"),
    ("act-eval/eval-reasoner-learned", "ACT + reasoner (learned WM)"),
    ("act-eval/eval-reasoner", "ACT + reasoner (simulator)"),
    # with --oracle only: the search's ceiling around each base (simulator, oracle value)
    ("bc/eval-reasoner-oracle", "BC + reasoner (simulator, oracle)"),
    ("act-eval/eval-reasoner-oracle", "ACT + reasoner (simulator, oracle)"),
)


def report_baseline(folders: list[str]) -> int:
    """Index in ``folders`` (the columns that ran, in ``SETTINGS`` order) of the run the
    report pairs the others against: BC alone, else ACT alone, else the first. (It was
    always 1, BC's place after the expert's row: without the expert, or with BC alone,
    the report paired against another column, or failed.)

    Example:
        >>> report_baseline(["bc/eval-base", "bc/eval-reasoner-learned"])
        0
    """
    for base in ("bc/eval-base", "act-eval/eval-base"):
        if base in folders:
            return folders.index(base)
    return 0


def _cell(successes: int, episodes: int) -> str:
    low, high = wilson_interval(successes, episodes)
    rate = successes / episodes if episodes else float("nan")
    return f"{100 * rate:.0f} [{100 * low:.0f}, {100 * high:.0f}]"


def main_table(out: Path) -> tuple[str, dict]:
    """Markdown table (task rows, setting columns: success % [95% CI]) and its data."""
    results = {}
    for folder, label in SETTINGS:
        path = out / folder / "results.json"
        if path.exists():
            results[label] = json.loads(path.read_text())
    labels = list(results)
    tasks = sorted({t for r in results.values() for t in r["tasks"]})
    lines = [
        "| task | " + " | ".join(labels) + " |",
        "|---|" + "---:|" * len(labels),
    ]
    for task in tasks + ["overall"]:
        cells = []
        for label in labels:
            r = results[label]["overall"] if task == "overall" else results[label]["tasks"][task]
            cells.append(_cell(r["successes"], r["episodes"]))
        name = "**overall**" if task == "overall" else task.removesuffix("-v3")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    episodes = {label: results[label]["overall"]["episodes"] for label in labels}
    lines.append("")
    lines.append("episodes per setting: " + ", ".join(f"{k} {v}" for k, v in episodes.items()))
    data = {
        label: {
            "overall": results[label]["overall"],
            "tasks": {t: results[label]["tasks"][t] for t in tasks},
        }
        for label in labels
    }
    return "\n".join(lines) + "\n", data


def run(args: argparse.Namespace) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    demos, act = out / "demos", out / "act"
    (out / "main_table_config.json").write_text(json.dumps(vars(args), indent=2, default=str))
    if (demos / "meta" / "info.json").exists():
        print(f"[demos] {demos} exists, skipping")
    else:
        info = collect(
            CollectConfig(
                suite=args.suite,
                episodes_per_task=args.demos_per_task,
                out=demos,
                seed=0,
                workers=args.workers,
            )
        )
        print(f"[demos] {info['episodes']} episodes, {info['frames']} frames -> {demos}")
    if "act" not in args.bases:
        print("[act] not in --bases, not trained")
    elif (act / "pretrained_model").exists():
        print(f"[act] {act} exists, skipping")
    else:
        info = train_lerobot(
            TrainLeRobotConfig(policy="act", data=demos, out=act, steps=args.act_steps)
        )
        print(f"[act] {info.get('seconds', float('nan')):.0f} s -> {act}")
    common = dict(
        suite=args.suite,
        eval_episodes=args.episodes,
        max_steps=args.max_steps,
        backend=args.backend,
        workers=args.workers,
        demos=demos,
        policy_steps=args.policy_steps,
        world_model_steps=args.world_model_steps,
        rollouts_per_task=args.rollouts_per_task,
        rollout_policy_episodes_per_task=args.rollout_policy_episodes_per_task,
        search_episodes_per_task=args.search_episodes_per_task,
        success_region_episodes_per_task=args.success_region_episodes_per_task,
        reasoner_args=args.reasoner_args,
        simulator_continuation=args.simulator_continuation,
        eval_oracle=args.oracle,
        skip=tuple(args.skip),
    )
    for name, policy, base_args, expert in (
        ("bc", "visuomotor", {}, True),
        ("act-eval", "lerobot", {"path": str(act)}, False),
    ):
        if name.removesuffix("-eval") not in args.bases:
            continue
        print(f"[{name}] the pipeline around {policy}")
        run_pipeline(
            PipelineConfig(
                **common,
                base_policy=policy,
                base_args=json.dumps(base_args),
                eval_expert=expert,
                out=out / name,
            )
        )
    settings = [(f, label) for f, label in SETTINGS if (out / f / "results.json").exists()]
    write_report(
        ReportConfig(
            runs=[out / f for f, _ in settings],
            names=[label for _, label in settings],
            baseline=report_baseline([f for f, _ in settings]),
            out=out / "report",
            title="Main table: two base policies, alone and with the reasoner",
            overwrite=True,
        )
    )
    table, data = main_table(out)
    (out / "main_table.md").write_text(table)
    (out / "main_table.json").write_text(json.dumps(data, indent=2))
    print(table)
    print(f"[report] {out / 'report' / 'report.md'}")


def parse_args(argv=None) -> argparse.Namespace:
    defaults = PipelineConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="bench_runs/main-table")
    p.add_argument("--suite", default="mw-dev")
    p.add_argument("--episodes", type=int, default=50, help="evaluation layouts per task")
    p.add_argument("--demos-per-task", type=int, default=50)
    p.add_argument("--act-steps", type=int, default=3000)
    p.add_argument("--policy-steps", type=int, default=5000, help="BC steps")
    p.add_argument("--world-model-steps", type=int, default=10_000)
    p.add_argument("--rollouts-per-task", type=int, default=5)
    p.add_argument(
        "--rollout-policy-episodes-per-task",
        type=int,
        default=25,
        help="the rollout policy's episodes per task, for the world model",
    )
    p.add_argument(
        "--search-episodes-per-task",
        type=int,
        # 35 (15, then 20 more) measured +5.5 points (26 fixed / 4 broken) where 15 gave
        # +5.2 (27 / 6) around BC (BENCHMARKS.md section 1)
        default=35,
        help="the reasoner's own episodes per task (learned world model), for the world "
        "model's second training (the pipeline's search_episodes_per_task)",
    )
    p.add_argument(
        "--success-region-episodes-per-task",
        type=int,
        # 25 took the development layouts around BC from 42 to 52 of 80 (14 fixed / 1
        # broken) with the same search episodes (BENCHMARKS.md section 5)
        default=25,
        help="the scripted expert's episodes per task across the success region's "
        "boundary, for the world model (the pipeline's success_region_episodes_per_task)",
    )
    p.add_argument("--max-steps", type=int, default=300)
    p.add_argument("--backend", default=defaults.backend, choices=("serial", "process", "ray"))
    p.add_argument("--workers", type=int, default=defaults.workers)
    p.add_argument(
        "--reasoner-args",
        default=defaults.reasoner_args,
        help="the reasoner's options, a JSON object (the pipeline's reasoner_args)",
    )
    p.add_argument(
        "--simulator-continuation",
        default=defaults.simulator_continuation,
        choices=("rollout-policy", "base"),
        help="who continues the simulator columns' branches after a correction: the "
        "distilled rollout policy, or the base itself on rendered frames (the pipeline's "
        "simulator_continuation)",
    )
    p.add_argument(
        "--oracle",
        action="store_true",
        help="also run each base's reasoner on the simulator with the oracle value",
    )
    p.add_argument("--bases", default="bc,act", help="the bases to run, of bc,act")
    p.add_argument(
        "--skip",
        default="",
        help="evaluation columns left out of this run, e.g. eval-expert,eval-reasoner",
    )
    args = p.parse_args(argv)
    args.bases = [b for b in args.bases.split(",") if b]
    args.skip = [s for s in args.skip.split(",") if s]
    if not args.bases or set(args.bases) - {"bc", "act"}:
        p.error(f"--bases {','.join(args.bases)}: choose among bc,act")
    try:
        PipelineConfig(skip=tuple(args.skip), eval_oracle=args.oracle)
    except ValueError as err:
        p.error(f"--skip: {err}")
    if args.episodes < 1 or args.demos_per_task < 1:
        p.error("--episodes and --demos-per-task must be >= 1")
    return args


if __name__ == "__main__":
    run(parse_args())
