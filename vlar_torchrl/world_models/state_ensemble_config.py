"""The architecture of a :class:`~vlar_torchrl.world_models.StateEnsembleWorldModel`.

Examples:
    >>> from vlar_torchrl.world_models import StateEnsembleConfig
    >>> config = StateEnsembleConfig(state_dim=39, action_dim=4, tasks=("reach", "push"))
    >>> config.input_dim
    45
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["REMOVED_OPTIONS", "SUCCESS_RULES", "StateEnsembleConfig"]

#: how the members' success probabilities combine (:attr:`StateEnsembleConfig.success_rule`)
SUCCESS_RULES = ("mean", "min")
#: options that models saved before their removal hold, each with the one value the model
#: still implements (a model saved with another is refused when it is loaded): a
#: separate success head measured no better than the shared one (BENCHMARKS.md section 1,
#: "A success head of its own"), nor a history of previous steps or a linear path beside
#: the MLP ("A world model that sees the previous steps")
REMOVED_OPTIONS = {
    "success_head": "shared",
    "relative_positions": [],
    "history": 0,
    "linear_skip": False,
}


@dataclass
class StateEnsembleConfig:
    """Architecture of a :class:`StateEnsembleWorldModel`.

    Attributes:
        state_dim: width of ``("observation", "state")``.
        action_dim: width of one action.
        chunk_size: H, actions per step (``None``: one action per step).
        members: ensemble size.
        hidden: width of each member's hidden layers.
        layers: hidden layers per member.
        success_threshold: predicted success probability at which a branch ends.
        success_rule: how the members' success probabilities combine: ``"mean"`` (their
            mean), or ``"min"`` (the least confident member's: success only where every
            member predicts it). A search takes the best of many imagined branches, so
            a head that is wrong on a few percent of them is wrong on the one it picks;
            ``"min"`` trades recall for fewer false successes.
        tasks: the instructions the model is conditioned on, in the order of its one-hot
            input (``None``: task-blind, no instruction read).
    """

    state_dim: int = 39
    action_dim: int = 4
    chunk_size: int | None = None
    members: int = 5
    hidden: int = 256
    layers: int = 2
    success_threshold: float = 0.5
    tasks: tuple[str, ...] | None = None
    success_rule: str = "mean"

    def __post_init__(self):
        if self.tasks is not None and not isinstance(self.tasks, str):
            self.tasks = tuple(self.tasks)  # a JSON list when loaded

    def validate(self) -> None:
        for name in ("state_dim", "action_dim", "members", "hidden", "layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.chunk_size is not None and self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1 or None, got {self.chunk_size}")
        if not 0.0 < self.success_threshold < 1.0:
            raise ValueError(f"success_threshold must be in (0, 1), got {self.success_threshold}")
        if self.success_rule not in SUCCESS_RULES:
            raise ValueError(
                f"success_rule must be one of {SUCCESS_RULES}, got {self.success_rule!r}"
            )
        if self.tasks is not None:
            tasks = self.tasks
            if (
                isinstance(tasks, str)
                or not tasks
                or not all(isinstance(t, str) and t for t in tasks)
                or len(set(tasks)) != len(tasks)
            ):
                raise ValueError(
                    f"tasks must be a non-empty list of distinct instruction strings (or None "
                    f"for a task-blind model), got {tasks!r}"
                )

    @property
    def num_tasks(self) -> int:
        return 0 if self.tasks is None else len(self.tasks)

    @property
    def input_dim(self) -> int:
        actions = self.action_dim * (self.chunk_size or 1)
        return self.state_dim + actions + self.num_tasks

    @classmethod
    def from_saved(cls, saved: dict) -> StateEnsembleConfig:
        """The config of a saved model's ``config.json`` entry: the
        :data:`REMOVED_OPTIONS` a model saved before their removal holds are dropped
        where they hold the value the model still implements, and refused otherwise."""
        saved = dict(saved)
        for name, kept in REMOVED_OPTIONS.items():
            value = saved.pop(name, kept)
            if value != kept:
                raise ValueError(
                    f"this world model was trained with {name}={value!r}, an option that "
                    f"was removed (only {name}={kept!r} remains): train it again with "
                    "`vlar train world-model`"
                )
        return cls(**saved)
