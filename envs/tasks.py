"""The 50 Meta-World v3 tasks, their language instructions and the named suites.

Instructions and difficulty groups come from LeRobot's Meta-World table
(``lerobot/envs/metaworld_config.json``), so a dataset collected here carries the same
task strings as LeRobot's own Meta-World data.

Examples:
    >>> from vlar_torchrl.envs import resolve_tasks, instruction_for
    >>> resolve_tasks("mw-dev")[:2]
    ['reach-v3', 'push-v3']
    >>> resolve_tasks("reach")
    ['reach-v3']
    >>> instruction_for("reach-v3")
    'Reach a goal position'
"""

from __future__ import annotations

import functools
import json
from importlib import resources

from .names import resolve_names

__all__ = [
    "MW_DEV",
    "all_tasks",
    "instruction_for",
    "resolve_tasks",
    "suite_names",
    "task_index",
]

MW_DEV = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "window-open-v3",
    "peg-insert-side-v3",
)


@functools.cache
def _lerobot_table() -> dict:
    path = resources.files("lerobot.envs").joinpath("metaworld_config.json")
    return json.loads(path.read_text())


@functools.cache
def all_tasks() -> tuple[str, ...]:
    """The 50 Meta-World v3 task names, in Meta-World's own order."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return tuple(ALL_V3_ENVIRONMENTS.keys())


@functools.cache
def _suites() -> dict[str, tuple[str, ...]]:
    groups = _lerobot_table()["DIFFICULTY_TO_TASKS"]
    suites = {"mw-dev": MW_DEV, "mt50": all_tasks()}
    suites.update({name: tuple(tasks) for name, tasks in groups.items()})
    return suites


def suite_names() -> list[str]:
    """Names of the predefined suites: ``mw-dev``, ``mt50`` and LeRobot's difficulty groups."""
    return list(_suites())


def _normalise(name: str) -> str:
    name = name.strip()
    return name if name.endswith("-v3") else f"{name}-v3"


def resolve_tasks(spec: str | list[str] | tuple[str, ...]) -> list[str]:
    """Turn a suite name, a task name, or a comma-separated list of either into task names.

    Task names may omit the ``-v3`` suffix. Duplicates are removed, order is kept.

    Raises:
        ValueError: for an unknown name, listing the valid suites and the closest tasks.
    """
    return resolve_names(spec, _suites(), all_tasks(), _normalise, empty_hint=" (e.g. 'mw-dev')")


def instruction_for(task: str) -> str:
    """The language instruction of a task, from LeRobot's Meta-World table."""
    (task,) = resolve_tasks(task)
    return _lerobot_table()["TASK_DESCRIPTIONS"][task]


def task_index(task: str) -> int:
    """A stable integer id of a task: its position in :func:`all_tasks`."""
    (task,) = resolve_tasks(task)
    return all_tasks().index(task)
