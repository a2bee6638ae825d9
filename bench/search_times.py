"""Decision time of logged searches, over the episodes of each task from index ``--from`` on.

``vlar inspect`` reports every episode of a run; this script leaves out each task's first
episodes, for runs extended with ``--episodes`` whose first episodes were timed under
different conditions (here: the 5 layouts per task run while each of the 2 workers had
2 math threads on 2 cores, before a fix). Outcomes are not affected; only the times are.

    python bench/search_times.py bench_runs/ablations/runs/k-2 bench_runs/peers/paper-24 --from 5
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vlar_torchrl.evaluation.inspect_run import search_statistics
from vlar_torchrl.evaluation.mcap_log import EPISODE_TOPIC, SEARCH_TOPIC, iter_complete_messages


def _episode_index(episode: str) -> int:
    """``reach-v3/12`` -> 12."""
    return int(episode.rsplit("/", 1)[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="run folders (holding eval.mcap) or .mcap files")
    parser.add_argument(
        "--from", dest="first", type=int, default=0, help="first episode index per task"
    )
    args = parser.parse_args()
    print(
        "| run | episodes | steps | searches | ms per search (mean / median / p95) "
        "| search ms per executed step |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for run in args.runs:
        path = Path(run) / "eval.mcap" if Path(run).is_dir() else Path(run)
        records, steps, episodes = [], 0, 0
        for topic, message in iter_complete_messages(path):
            if topic not in (SEARCH_TOPIC, EPISODE_TOPIC):
                continue
            record = json.loads(message.data)
            if _episode_index(record["episode"]) < args.first:
                continue
            if topic == SEARCH_TOPIC:
                records.append(record)
            else:
                steps += record["length"]
                episodes += 1
        stats = search_statistics(records)
        if stats is None or steps == 0:
            print(f"| {run} | {episodes} | {steps} | 0 | - | - |")
            continue
        t = {k: 1000 * v for k, v in stats["time_s"].items()}
        per_step = t["mean"] * stats["searches"] / steps
        print(
            f"| {run} | {episodes} | {steps} | {stats['searches']} | "
            f"{t['mean']:.1f} / {t['median']:.1f} / {t['p95']:.1f} | {per_step:.1f} |"
        )


if __name__ == "__main__":
    main()
