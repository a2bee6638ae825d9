"""Read a run's MCAP log back: each episode's outcome, and what each of its searches did.

``vlar eval`` writes ``eval.mcap`` into its ``--out`` folder: one ``/episode`` summary per
episode, and, for the reasoner, one ``/search`` record per search (its step, the root's
children with their Q and value, the chosen child, timings). This reads them with the
project's readers, which also read the finished episodes of a run that was killed
(docs/evaluation.md lists the topics; ``vlar inspect`` prints the same statistics).

vlar eval --policy reasoner --suite reach --episodes 2 --env.max-steps 60 --out runs/r
python examples/read_run.py runs/r
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vlar_torchrl.evaluation import inspect_mcap, read_episodes
from vlar_torchrl.evaluation.mcap_log import SEARCH_TOPIC, iter_complete_messages


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("run", type=Path, help="a run folder of vlar eval, or its eval.mcap")
    parser.add_argument("--show", type=int, default=3, help="searches shown per episode")
    args = parser.parse_args()
    path = args.run / "eval.mcap" if args.run.is_dir() else args.run

    searches: dict[str, list[dict]] = {}
    for topic, message in iter_complete_messages(path):
        if topic == SEARCH_TOPIC:
            record = json.loads(message.data)
            searches.setdefault(record["episode"], []).append(record)

    for episode in read_episodes(path):
        name, records = episode["episode"], searches.get(episode["episode"], [])
        outcome = "success" if episode["success"] else "failure"
        print(f"{name}: {outcome} in {episode['length']} steps, {len(records)} searches")
        for r in records[: args.show]:
            q = [c["q"] for c in r["children"] if c["count"] and c["q"] is not None] or [0.0]
            print(
                f"  step {r['step']:3d}: chose child {r['chosen']} of {len(r['children'])}, "
                f"Q {min(q):.3f} to {max(q):.3f}, {1e3 * r['time_s']:.0f} ms"
                + (" (fell back to the base)" if r["fallback"] else "")
            )

    stats = inspect_mcap(path)["search"]  # what `vlar inspect` prints, over every search
    if stats is None:
        print("no searches: the run's policy is not a reasoner")
        return
    print(
        f"all: {stats['searches']} searches, {1e3 * stats['time_s']['mean']:.0f} ms mean, "
        f"world model {100 * stats['model_time_share']:.0f}% of it, "
        f"base's own child kept {100 * stats['proposal_chosen_rate']:.0f}%, "
        f"fallbacks {100 * stats['fallback_rate']:.0f}%"
    )


if __name__ == "__main__":
    main()
