"""Evaluation throughput: episodes per minute on the serial, process and Ray backends.

For the base policy alone and for the reasoner around it, runs the same episodes (the
same layouts) with ``vlar eval``'s runner on each backend, side by side in one run, and
prints episodes per minute, the speed-up over serial, and whether every episode came out
the same as on the serial backend. Wall time counts everything a user waits for: starting
worker processes or the local Ray instance, building envs and policies, the episodes.
Each measurement runs in a fresh Python process, as each ``vlar eval`` command would: a
backend measured after another in the same process ran slower than alone (the earlier
run's envs, renderers and threads stay in the parent), so side by side in one process
was not a fair comparison.

The base policy is the scripted ``drifting-expert`` unless ``--base`` names another (a
trained one: ``--base visuomotor --base-args '{"path": "runs/main/policy"}'``). The
reasoner uses the simulator world model and the oracle value with the KDE prior fitted on
``--demos`` (a LeRobot dataset); without it, scripted demonstrations of the tasks are
collected first into the output folder.

    python bench/eval_throughput.py [--tasks reach,push,drawer-close,button-press]
        [--episodes 4] [--workers 2] [--max-steps 150] [--search '{"num_children": 4}']
        [--base drifting-expert --base-args '{}'] [--demos DATASET] [--out bench_runs/throughput]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from vlar_torchrl.envs import MetaWorldConfig  # noqa: E402

from vlar_torchrl.evaluation import EvalConfig, evaluate, read_episodes  # noqa: E402

FIELDS = ("task", "episode_index", "episode_seed", "success", "length", "return")


def _run(policy, policy_args, backend, workers, args, out):
    cfg = EvalConfig(
        policy=policy,
        policy_args=json.dumps(policy_args),
        suite=args.tasks,
        episodes=args.episodes,
        seed=args.seed,
        num_envs=1,
        backend=backend,
        workers=workers,
        log_images=False,
        out=out,
        env=MetaWorldConfig(render=args.render, max_steps=args.max_steps),
    )
    t0 = time.perf_counter()
    result = evaluate(cfg, progress=False)
    seconds = time.perf_counter() - t0
    episodes = sorted(tuple(e[f] for f in FIELDS) for e in read_episodes(out / "eval.mcap"))
    return seconds, result, episodes


def _measure(args) -> None:
    """In a fresh process: one policy on one backend; prints one JSON line."""
    name, backend, workers = args.measure.split(",")
    policy, policy_args = _policies(args)[name]
    out = Path(args.out) / f"{name}-{backend}"
    seconds, result, episodes = _run(policy, policy_args, backend, int(workers), args, out)
    rate = result["overall"]["success_rate"]
    print(json.dumps({"seconds": seconds, "success_rate": rate, "episodes": episodes}))


def _policies(args) -> dict:
    base_args = json.loads(args.base_args)
    return {
        "base": (args.base, base_args),
        "reasoner": (
            "reasoner",
            {
                "prior": args.demos,
                "base": args.base,
                "base_args": base_args,
                "planner": "paper",
                "search": json.loads(args.search),
            },
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default="reach,push,drawer-close,button-press")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per task")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--base", default="drifting-expert")
    parser.add_argument("--base-args", default="{}")
    parser.add_argument("--render", action="store_true", help="render camera frames")
    parser.add_argument(
        "--search",
        default='{"num_children": 4, "max_depth": 2, "num_samples": 64}',
        help="MCTSConfig fields of the reasoner",
    )
    parser.add_argument("--demos", default=None, help="LeRobot dataset for the KDE prior")
    parser.add_argument("--out", default=None, help="keep the runs here (default: a temp dir)")
    parser.add_argument("--measure", default=None, help=argparse.SUPPRESS)  # internal
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ.get("VLAR_NUM_THREADS", "1")))
    os.environ.setdefault("VLAR_NUM_THREADS", "1")

    if args.measure:
        return _measure(args)

    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="vlar-throughput-"))
    if root.exists() and any(root.iterdir()):
        raise SystemExit(f"{root} is not empty: choose another --out")
    root.mkdir(parents=True, exist_ok=True)
    demos = args.demos
    if demos is None:
        from vlar_torchrl.trainers.collect import CollectConfig, collect

        demos = str(root / "demos")
        collect(
            CollectConfig(
                suite=args.tasks,
                episodes_per_task=5,
                out=Path(demos),
                env=MetaWorldConfig(render=False),
            )
        )
    args.demos = demos
    backends = [("serial", 1), ("process", args.workers), ("ray", args.workers)]
    n = args.episodes * len(args.tasks.split(","))
    print(
        f"{n} episodes ({args.episodes} per task of {args.tasks}, at most {args.max_steps} "
        f"steps), {os.cpu_count()} CPUs, {torch.get_num_threads()} torch thread(s) per "
        "process, one env per worker"
    )
    rows = [("policy", "backend", "workers", "wall s", "episodes/min", "speed-up", "same")]
    for name in _policies(args):
        reference = serial_seconds = None
        for backend, workers in backends:
            command = [sys.executable, __file__, *sys.argv[1:], "--out", str(root)]
            command += ["--demos", demos, "--measure", f"{name},{backend},{workers}"]
            done = subprocess.run(command, check=True, stdout=subprocess.PIPE, text=True)
            measured = json.loads(done.stdout.strip().splitlines()[-1])
            seconds = measured["seconds"]
            episodes = [tuple(e) for e in measured["episodes"]]
            if reference is None:
                reference, serial_seconds = episodes, seconds
            rows.append(
                (
                    name,
                    backend,
                    str(workers),
                    f"{seconds:.1f}",
                    f"{60 * n / seconds:.1f}",
                    f"{serial_seconds / seconds:.2f}x",
                    "yes" if episodes == reference else "NO",
                )
            )
            rate = 100 * measured["success_rate"]
            print(f"  {name:8s} {backend:7s}: {seconds:6.1f} s, success {rate:.1f}%", flush=True)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    print("\n".join(lines))
    if not args.out:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
