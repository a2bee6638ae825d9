"""The main job's stages on two cores: collection workers and training threads, side by side.

The pipeline (``vlar run``) collects its training data task by task and trains its parts
one after another in one process. This measures, in one run, what its two uses of a
second core buy:

* **collection**: ``vlar collect`` of the scripted expert's demonstrations with
  ``--workers 1`` and ``--workers 2`` (tasks side by side in worker processes), wall
  time and whether the two datasets hold the same frames;
* **training**: ``vlar train policy`` (the visuomotor BC, the main job's longest training)
  at 1 and 2 math threads (``VLAR_NUM_THREADS``, the pipeline's ``train_threads``), wall
  time and the largest difference between the two sets of weights.

Each measurement runs as its own command in a fresh process, as a user runs it (start-up
included). The ratios are what to read: absolute times vary between hosts by a factor of
several (BENCHMARKS.md section 5).

    python bench/pipeline_cores.py [--suite mw-dev] [--episodes-per-task 3]
        [--policy-steps 300] [--out bench_runs/pipeline-cores]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _vlar(args: list[str], threads: int = 1) -> float:
    """Seconds of one ``vlar`` command in a fresh process."""
    env = {**os.environ, "VLAR_NUM_THREADS": str(threads), "OMP_NUM_THREADS": str(threads)}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "vlar_torchrl.cli", *args], check=True, env=env)
    return time.perf_counter() - t0


def _columns(root: Path) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    data = LeRobotDataset("vlar/metaworld-demos", root=root).hf_dataset
    return {k: np.stack(data[k]) for k in ("action", "observation.state", "episode_seed")}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="mw-dev")
    p.add_argument("--episodes-per-task", type=int, default=3)
    p.add_argument("--policy-steps", type=int, default=300)
    p.add_argument("--out", default="bench_runs/pipeline-cores")
    args = p.parse_args(argv)
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)  # every figure is measured in this run
    out.mkdir(parents=True)
    collect = ["collect", "--suite", args.suite, "--episodes-per-task", str(args.episodes_per_task)]
    seconds = {}
    for workers in (1, 2):
        dest = out / f"demos-workers{workers}"
        seconds[f"collect, {workers} worker(s)"] = _vlar(
            [*collect, "--out", str(dest), "--workers", str(workers)]
        )
    one, two = _columns(out / "demos-workers1"), _columns(out / "demos-workers2")
    same_data = all(np.array_equal(one[k], two[k]) for k in one)  # shapes included

    from safetensors.torch import load_file

    weights = {}
    for threads in (1, 2):
        dest = out / f"policy-threads{threads}"
        train = ["train", "policy", "--data", str(out / "demos-workers1"), "--out", str(dest)]
        seconds[f"train policy, {threads} thread(s)"] = _vlar(
            [*train, "--steps", str(args.policy_steps)], threads=threads
        )
        weights[threads] = load_file(str(dest / "model.safetensors"))
    weight_diff = max((weights[1][k] - weights[2][k]).abs().max().item() for k in weights[1])

    result = {
        "seconds": seconds,
        "collect speed-up (1 worker / 2)": seconds["collect, 1 worker(s)"]
        / seconds["collect, 2 worker(s)"],
        "train speed-up (1 thread / 2)": seconds["train policy, 1 thread(s)"]
        / seconds["train policy, 2 thread(s)"],
        "collected the same frames": bool(same_data),
        "largest weight difference, 1 vs 2 threads": weight_diff,
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "args": vars(args),
    }
    for name, s in seconds.items():
        print(f"{name:32s} {s:8.1f} s")
    print(
        f"collection on 2 workers: {result['collect speed-up (1 worker / 2)']:.2f}x faster, "
        f"same frames: {result['collected the same frames']}"
    )
    print(
        f"training at 2 threads: {result['train speed-up (1 thread / 2)']:.2f}x faster, "
        f"largest weight difference {weight_diff:.2g}"
    )
    (out / "pipeline_cores.json").write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
