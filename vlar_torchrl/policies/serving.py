"""Whether the saved parts a policy's options name can serve the tasks of a run, checked
before its first episode: a per-task world model or prior, a policy trained on some
instructions, cannot serve a task whose instruction it never saw, and every episode of
that task would fail the same way. A factory declares the check as ``check_tasks(kwargs,
{task: instruction})`` (the reasoner's and the visuomotor policy's, see
:mod:`vlar_torchrl.policies.registry`); the runner calls :func:`check_policy_tasks`.

Example:
    >>> check_parts_serve({"the prior": "no/such/folder"}, {"reach-v3": "Reach a goal"})
"""

from __future__ import annotations

from vlar_torchrl.pretrained import read_pretrained_config

__all__ = [
    "check_parts_serve",
    "check_policy_folder_tasks",
    "check_policy_tasks",
    "check_reasoner_tasks",
    "known_instructions",
    "saved_config",
]


def saved_config(folder) -> tuple[dict, dict]:
    """The ``config.json`` of a saved folder and its ``"config"`` entry; both empty for a
    name, a missing or a corrupt folder (whatever loads it then reports the folder)."""
    try:
        meta = read_pretrained_config(folder)
    except (OSError, ValueError, TypeError):
        return {}, {}
    config = meta.get("config")
    return meta, config if isinstance(config, dict) else {}


def known_instructions(folder) -> list[str] | None:
    """The instructions the saved part in ``folder`` was trained (or fitted) on: a
    per-task world model's or prior's ``tasks``, a policy's ``instructions``; ``None``
    for a part that serves any task, a name, or an unreadable folder (whatever loads it
    then reports the folder)."""
    meta, config = saved_config(folder)
    for known in (meta.get("tasks"), config.get("tasks"), config.get("instructions")):
        if isinstance(known, list) and known and all(isinstance(k, str) for k in known):
            return known
    return None


#: how to make a part of each role serve a task it does not know
_SERVE_FIX = {
    "world model": "train it on data of the task (vlar train world-model --data ...) or a "
    "task-blind one (--no-per-task)",
    "prior": "fit it on data of the task (vlar train prior --dataset ...) or with per_task false",
}


def check_parts_serve(parts: dict[str, str], instructions: dict[str, str]) -> None:
    """Refuse, before any episode, a run whose saved part cannot serve one of its tasks:
    ``parts`` is ``{role: folder}`` (``"the reasoner's world model"``...), ``instructions``
    ``{task: instruction}``. A ``ValueError`` names the part, the tasks and the fix."""
    for role, folder in parts.items():
        known = known_instructions(folder)
        if known is None:
            continue
        missing = [task for task, text in instructions.items() if text not in known]
        if missing:
            kind = next((k for k in _SERVE_FIX if role.endswith(k)), None)
            fix = _SERVE_FIX.get(kind, "train it on data of the task")
            raise ValueError(
                f"{role} {folder} cannot serve task(s) {', '.join(missing)}: it knows only "
                f"the {len(known)} task(s) it was trained on; {fix}, or leave the task(s) "
                "out of --suite"
            )


def _reasoner_parts(kwargs: dict) -> dict[str, str]:
    """``{role: folder}`` of the saved parts the reasoner's options name."""
    parts = {}
    models = kwargs.get("world_model")
    models = list(models) if isinstance(models, (list, tuple)) else [models]
    for i, folder in enumerate(models):
        if isinstance(folder, str) and folder != "simulator":
            label = "the reasoner's world model" + (f" {i}" if len(models) > 1 else "")
            parts[label] = folder
    for key, role in (("value", "value"), ("prior", "prior")):
        if isinstance(kwargs.get(key), str):
            parts[f"the reasoner's {role}"] = kwargs[key]
    for key, role in (("base_args", "base policy"), ("rollout_policy_args", "rollout policy")):
        args = kwargs.get(key)
        if isinstance(args, dict) and isinstance(args.get("path"), str):
            parts[f"the reasoner's {role}"] = args["path"]
    return parts


def check_reasoner_tasks(kwargs: dict, instructions: dict[str, str]) -> None:
    """The ``reasoner`` policy's ``check_tasks``: every saved part its options name."""
    check_parts_serve(_reasoner_parts(kwargs), instructions)


def check_policy_folder_tasks(kwargs: dict, instructions: dict[str, str]) -> None:
    """``check_tasks`` of a policy loaded from the folder ``path`` (``visuomotor``)."""
    if isinstance(kwargs.get("path"), str):
        check_parts_serve({"the policy": kwargs["path"]}, instructions)


def check_policy_tasks(factory, kwargs: dict, instructions: dict[str, str]):
    """A factory's ``check_tasks(kwargs, {task: instruction})``, if it has one: the
    saved parts its options name must know every task of the run."""
    check = getattr(factory, "check_tasks", None)
    if check is not None:
        check(kwargs, instructions)
