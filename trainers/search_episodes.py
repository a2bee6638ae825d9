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

from vlar_torchrl.benchmarks import get_benchmark
from vlar_torchrl.pretrained import check_weight_files

from .collect import collect
from .stage_inputs import check_stage_inputs, parts_of

__all__ = ["SEARCH_EPISODES_SEED_OFFSET", "collect_search_episodes", "search_episodes_seed"]

#: the search's own episodes are on layouts ``seed + 38000`` on: unseen in the
#: demonstrations (``seed`` on), the base's rollouts (``seed + 30000`` on), the rollout
#: policy's episodes (``seed + 32000`` on) and the evaluations (``seed + 20000`` on)
SEARCH_EPISODES_SEED_OFFSET = 38_000


def search_episodes_seed(seed: int, episodes_per_task: int, search_round: int) -> int:
    """The layout seed of round ``search_round`` (from 1) of the search's episodes: each
    round seeds its tasks' layouts ``episodes_per_task`` after the round before, a seed
    no earlier round used.

    Example:
        >>> search_episodes_seed(0, 15, 1), search_episodes_seed(0, 15, 2)
        (38000, 38015)
    """
    if search_round < 1:
        raise ValueError(f"search_round counts from 1, got {search_round}")
    return seed + SEARCH_EPISODES_SEED_OFFSET + (search_round - 1) * episodes_per_task


def collect_search_episodes(
    cfg, reasoner_args: dict, out: Path, progress: bool, search_round: int = 1
) -> Path | None:
    """Collect (or keep) ``cfg.search_episodes_per_task`` episodes per task of the
    ``reasoner`` policy with ``reasoner_args`` (its learned world model among them) into
    ``out``, successes and failures alike; the dataset's folder, or ``None`` when none
    are asked for. Round ``search_round`` (from 1) takes the layouts after the earlier
    rounds' (:func:`search_episodes_seed`)."""
    if cfg.search_episodes_per_task == 0:
        print("[collect-search-episodes] not needed (search_episodes_per_task 0)")
        return None
    if "world_model" not in reasoner_args:
        raise ValueError(
            "collect-search-episodes runs the reasoner on the learned world model, but its "
            "options name no world_model"
        )
    # a model trained again since would mix its episodes with the old model's
    check_weight_files(*parts_of(reasoner_args).values())  # damage is not a retrained part
    check_stage_inputs(out.parent, f"collect-{out.name}", out, reasoner_args)
    asked = cfg.search_episodes_per_task
    missing = asked
    if (out / "meta" / "info.json").exists():
        have = _episodes_per_task(out)
        tasks = get_benchmark(cfg.benchmark).resolve_tasks(cfg.suite)
        counts = {t: have.pop(t, 0) for t in tasks}
        if have or max(counts.values()) > asked or len(set(counts.values())) > 1:
            raise FileExistsError(
                f"[collect-search-episodes] {out} holds {counts | have} episodes per task, "
                f"and this run asks for {asked} of each task of {list(tasks)}: move {out} "
                "aside (or delete it) to collect them again"
            )
        missing = asked - next(iter(counts.values()))
        if missing == 0:
            print(f"[collect-search-episodes] {out} exists, skipping")
            return out
        # more asked than a run before collected: the next layouts, added to the dataset
        print(f"[collect-search-episodes] {out}: adding {missing} episodes per task")
    info = collect(
        cfg.episodes_config(
            "reasoner",
            reasoner_args,
            missing,
            out,
            search_episodes_seed(cfg.seed, asked, search_round),
            cfg.env_config(),
            append=missing < asked,
        ),
        progress=progress,
    )
    print(
        f"[collect-search-episodes] {info['episodes']} episodes of the reasoner on "
        f"{reasoner_args['world_model']} ({info['success_rate']:.0%} successful), "
        f"{info['frames']} frames -> {out}"
    )
    return out


def _episodes_per_task(folder: Path) -> dict:
    """Episodes per task that the collections of ``folder`` kept (its ``vlar/collect-*.json``
    records, one per ``vlar collect`` that wrote it)."""
    counts: dict = {}
    for record in sorted((folder / "vlar").glob("collect-*.json")):
        for task in json.loads(record.read_text())["tasks"]:
            counts[task["task"]] = counts.get(task["task"], 0) + task["episodes"]
    return counts
