"""The features of a collected LeRobot dataset, and the checks before appending to one.

:func:`dataset_features` is the feature specification ``vlar collect`` writes for a
benchmark and env config; :func:`existing_seed_start` checks that an existing dataset
was collected the same way (its features, its camera and render quality) before
``--append`` adds episodes, and gives the next unused layout seed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from vlar_torchrl.envs.metaworld_env import AGENT_POS_DIM

from vlar_torchrl.benchmarks import DEFAULT_BENCHMARK, Benchmark, get_benchmark

__all__ = ["FULL_STATE", "dataset_features", "existing_seed_start"]

#: where a dataset in LeRobot's Meta-World convention (``observation.state`` the 4-D
#: ``agent_pos``, ``--env.agent-pos``) keeps the full state
FULL_STATE = "vlar.state"


def dataset_features(env, video: bool, benchmark: Benchmark | str = DEFAULT_BENCHMARK) -> dict:
    """The LeRobot feature specification of the demonstrations of ``benchmark``, whose
    env config is ``env``."""
    bench = get_benchmark(benchmark)
    names = list(bench.action_names)
    state_dim = bench.state_dim
    if getattr(env, "agent_pos", False):
        # LeRobot's Meta-World convention: policies read the 4-D agent_pos as
        # observation.state; the full state stays in the dataset under a name LeRobot's
        # policies do not take as an input (only "observation.*" keys are inputs)
        state_dim = AGENT_POS_DIM
    features = {
        "observation.state": {"dtype": "float32", "shape": (state_dim,), "names": None},
        "action": {"dtype": "float32", "shape": (len(names),), "names": names},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "episode_seed": {"dtype": "int64", "shape": (1,), "names": None},
    }
    if state_dim != bench.state_dim:
        features[FULL_STATE] = {"dtype": "float32", "shape": (bench.state_dim,), "names": None}
    if getattr(env, "render", False):
        size = env.image_size
        features["observation.image"] = {
            "dtype": "video" if video else "image",
            "shape": (size, size, 3),
            "names": ["height", "width", "channels"],
        }
    return features


def _comparable(features: dict) -> dict:
    """Features without LeRobot's own bookkeeping columns and video info, shapes as lists."""
    skip = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
    return {
        k: {"dtype": v["dtype"], "shape": list(v["shape"])}
        for k, v in features.items()
        if k not in skip
    }


def existing_seed_start(out: Path, cfg) -> int:
    """Check an existing dataset's features and return the next unused episode seed."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from vlar_torchrl.data import check_dataset_files

    check_dataset_files(out)  # a missing or truncated file: named, not "cannot download"
    dataset = LeRobotDataset(cfg.repo_id, root=out)
    wanted = _comparable(dataset_features(cfg.env, cfg.video, cfg.get_benchmark()))
    have = _comparable(dataset.meta.features)
    if wanted != have:
        diff = sorted(k for k in set(wanted) | set(have) if wanted.get(k) != have.get(k))
        raise ValueError(
            f"cannot append to {out}: its features differ from this collection's in "
            f"{', '.join(diff)} (have {[have.get(k) for k in diff]}, collecting "
            f"{[wanted.get(k) for k in diff]}); collect with the same image size, camera "
            "and video setting, or into a new --out"
        )
    _check_camera(out, cfg, have)
    seeds = np.asarray(dataset.hf_dataset["episode_seed"]).reshape(-1)
    return max(cfg.seed, int(seeds.max()) + 1) if seeds.size else cfg.seed


def _check_camera(out: Path, cfg, features: dict) -> None:
    """Refuse to append frames of another camera or render quality than the dataset's
    (its collections' saved configs ``vlar/collect-*.json`` name theirs): the features
    would match, the frames would not."""
    camera = getattr(cfg.env, "camera", None)
    if camera is None or not any(v["dtype"] in ("image", "video") for v in features.values()):
        return
    wanted = {"camera": camera, "render_quality": getattr(cfg.env, "render_quality", "fast")}
    for saved in sorted((out / "vlar").glob("collect-*.json")):
        try:
            env = json.loads(saved.read_text())["config"]["env"]
        except (OSError, ValueError, KeyError, TypeError):
            continue  # not ours to judge: the features matched
        if not isinstance(env, dict) or not env.get("render", True):
            continue
        have = {"camera": env.get("camera"), "render_quality": env.get("render_quality", "fast")}
        for option, value in wanted.items():
            if have[option] is not None and have[option] != value:
                flag = option.replace("_", "-")
                raise ValueError(
                    f"cannot append to {out}: its frames are from {option} {have[option]!r} "
                    f"({saved}), this collection's from {value!r}; collect with the same "
                    f"image size, camera, render quality and video setting (--env.{flag} "
                    f"{have[option]}), or into a new --out"
                )
