"""The architecture of a :class:`~vlar_torchrl.world_models.StateEnsembleWorldModel`.

Examples:
    >>> from vlar_torchrl.world_models import StateEnsembleConfig
    >>> config = StateEnsembleConfig(state_dim=39, action_dim=4, history=2)
    >>> config.input_dim, config.history_dim
    (129, 86)
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SUCCESS_HEADS", "SUCCESS_RULES", "StateEnsembleConfig"]

#: how the members' success probabilities combine (:attr:`StateEnsembleConfig.success_rule`)
SUCCESS_RULES = ("mean", "min")
#: where the success logit comes from (:attr:`StateEnsembleConfig.success_head`)
SUCCESS_HEADS = ("shared", "separate")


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
        success_head: ``"shared"``: the success logit is one more output of each
            member's dynamics MLP; ``"separate"``: each member has a success MLP of its
            own (``hidden`` wide, ``layers`` deep) on the same input plus the
            ``relative_positions`` features.
        relative_positions: pairs ``(i, j)`` of state dims where two 3-D positions
            start; the separate success head also reads ``state[i:i+3] - state[j:j+3]``
            and its length, for each pair (Meta-World's:
            :data:`vlar_torchrl.envs.metaworld_scene.RELATIVE_POSITIONS`).
        history: K, the previous ``(state, action)`` pairs the model reads beside the
            state (``("observation", "history")``, :mod:`.state_history`), and carries
            along a branch; the env must give them (``state_history=K``). The network
            reads the history's states as the steps between them (velocities). 0: none.
        linear_skip: each member's state delta also has a linear path from its
            normalised input, beside the MLP: the hand follows its actions nearly
            linearly, and around ACT a least-squares fit of the hand's step predicted it
            better (0.050 cm) than the MLP (0.072).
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
    success_head: str = "shared"
    relative_positions: tuple[tuple[int, int], ...] = ()
    history: int = 0
    linear_skip: bool = False

    def __post_init__(self):
        if self.tasks is not None and not isinstance(self.tasks, str):
            self.tasks = tuple(self.tasks)  # a JSON list when loaded
        if not isinstance(self.relative_positions, str):  # JSON lists when loaded
            self.relative_positions = tuple(
                tuple(pair) if isinstance(pair, (list, tuple)) else pair
                for pair in self.relative_positions
            )

    def validate(self) -> None:
        for name in ("state_dim", "action_dim", "members", "hidden", "layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.chunk_size is not None and self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1 or None, got {self.chunk_size}")
        if self.history < 0:
            raise ValueError(f"history must be >= 0, got {self.history}")
        if self.history and self.chunk_size is not None:
            raise ValueError(
                "history is read by a one-action model: leave chunk_size unset, or history 0"
            )
        if not 0.0 < self.success_threshold < 1.0:
            raise ValueError(f"success_threshold must be in (0, 1), got {self.success_threshold}")
        if self.success_rule not in SUCCESS_RULES:
            raise ValueError(
                f"success_rule must be one of {SUCCESS_RULES}, got {self.success_rule!r}"
            )
        if self.success_head not in SUCCESS_HEADS:
            raise ValueError(
                f"success_head must be one of {SUCCESS_HEADS}, got {self.success_head!r}"
            )
        pairs = self.relative_positions
        if pairs and self.success_head != "separate":
            raise ValueError(
                "relative_positions feed the separate success head: set success_head "
                '"separate", or leave relative_positions empty'
            )
        last = self.state_dim - 3
        for pair in (pairs,) if isinstance(pairs, str) else pairs:
            if (
                not isinstance(pair, tuple)
                or len(pair) != 2
                or not all(isinstance(d, int) and not isinstance(d, bool) for d in pair)
                or not all(0 <= d <= last for d in pair)
            ):
                raise ValueError(
                    f"relative_positions must be pairs (i, j) of state dims in [0, {last}] "
                    f"where a 3-D position starts (state_dim {self.state_dim}), got {pair!r}"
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
    def history_dim(self) -> int:
        """Width of ``("observation", "history")``: ``history`` pairs of state and action."""
        return self.history * (self.state_dim + self.action_dim)

    @property
    def input_dim(self) -> int:
        actions = self.action_dim * (self.chunk_size or 1)
        return self.state_dim + actions + self.history_dim + self.num_tasks

    @property
    def success_input_dim(self) -> int:
        """Width of the separate success head's input: the model's input, then an offset
        (3) and its length (1) per relative position."""
        return self.input_dim + 4 * len(self.relative_positions)
