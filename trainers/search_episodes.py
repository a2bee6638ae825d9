"""The pipeline's stage that shows the world model what the search's own choices do.

The horizon search replaces the base's action by the correction whose look-ahead in the
learned world model reaches success, or scores best. It takes the best of k imagined
branches, so a model that is wrong on a few percent of branches is wrong on the branch
it picks, and the states those corrections lead to are the ones its training data
holds least: the demonstrations, the base's rollouts and the rollout policy's episodes
never took them. ``collect-search-episodes`` runs the reasoner itself (the learned
world model just trained, the learned value, the run's reasoner options) in the
simulator, on layouts no evaluation uses, and ``retrain-world-model`` trains the world
model again on its data plus these episodes: the corrections the first model believed
in, labelled by what really followed them. This is DAgger's data aggregation, with the
search in the learner's place (BENCHMARKS.md section 5, "The world model trained on
the search's own episodes").

Example:
    >>> from vlar_torchrl.trainers.search_episodes import SEARCH_EPISODES_SEED_OFFSET
    >>> SEARCH_EPISODES_SEED_OFFSET
    38000
"""

from __future__ import annotations

import json
from pathlib import Path

from .collect import CollectConfig, collect

__all__ = ["SEARCH_EPISODES_SEED_OFFSET", "collect_search_episodes"]

#: the search's own episodes are on layouts ``seed + 38000`` on: unseen in the
#: demonstrations (``seed`` on), the base's rollouts (``seed + 30000`` on), the rollout
#: policy's episodes (``seed + 32000`` on) and the evaluations (``seed + 20000`` on)
SEARCH_EPISODES_SEED_OFFSET = 38_000


def collect_search_episodes(cfg, reasoner_args: dict, out: Path, progress: bool) -> Path | None:
    """Collect (or keep) ``cfg.search_episodes_per_task`` episodes per task of the
    ``reasoner`` policy with ``reasoner_args`` (its learned world model among them) into
    ``out``, successes and failures alike; the dataset's folder, or ``None`` when none
    are asked for."""
    if cfg.search_episodes_per_task == 0:
        print("[collect-search-episodes] not needed (search_episodes_per_task 0)")
        return None
    if "world_model" not in reasoner_args:
        raise ValueError(
            "collect-search-episodes runs the reasoner on the learned world model, but its "
            "options name no world_model"
        )
    if (out / "meta" / "info.json").exists():
        print(f"[collect-search-episodes] {out} exists, skipping")
        return out
    info = collect(
        CollectConfig(
            suite=cfg.suite,
            policy="reasoner",
            policy_args=json.dumps(reasoner_args, sort_keys=True),
            keep="all",
            episodes_per_task=cfg.search_episodes_per_task,
            max_attempts=1,
            out=out,
            seed=cfg.seed + SEARCH_EPISODES_SEED_OFFSET,
            num_envs=cfg.num_envs,
            benchmark=cfg.benchmark,
            env=cfg.env_config(),
        ),
        progress=progress,
    )
    print(
        f"[collect-search-episodes] {info['episodes']} episodes of the reasoner on "
        f"{reasoner_args['world_model']} ({info['success_rate']:.0%} successful), "
        f"{info['frames']} frames -> {out}"
    )
    return out
