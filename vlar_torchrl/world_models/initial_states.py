"""Initial states for a world model's ``reset()``, as a ``ModelBasedEnvBase`` user expects.

The planner always resets a world model from given roots (``reset(td)`` with the states
under the model's state key). TorchRL's own tools call ``reset()`` with nothing
(``check_env_specs``, ``rollout``, a collector's automatic resets), so a world model may
also be given a source of initial states: :class:`InitialStates`, a TensorDict of states
(collected episodes' first observations, say) drawn from with a seeded generator.
``world_model.set_seed(s)`` reseeds it; reset with given roots ignores it.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from vlar_torchrl.world_models.initial_states import InitialStates
    >>> states = TensorDict({("observation", "state"): torch.arange(5.0).reshape(5, 1)}, [5])
    >>> source = InitialStates(states, seed=0)
    >>> first = source.sample(torch.Size([3]))
    >>> first.batch_size, first["observation", "state"].shape
    (torch.Size([3]), torch.Size([3, 1]))
    >>> _ = source.manual_seed(0)
    >>> torch.equal(source.sample(torch.Size([3]))["observation", "state"],
    ...             first["observation", "state"])
    True
    >>> source.sample(torch.Size([])).batch_size
    torch.Size([])
"""

from __future__ import annotations

import math

import torch
from tensordict import NestedKey, TensorDictBase

__all__ = ["InitialStates", "SampledReset"]


class InitialStates:
    """Draws initial states, with replacement, from ``states`` ``[N, ...]``.

    Args:
        states: a TensorDict of batch size ``[N]`` (N >= 1) holding what the world
            model's reset reads (its state key, and any other key it needs).
        seed: seed of the generator that draws the rows.
    """

    def __init__(self, states: TensorDictBase, *, seed: int = 0):
        if not isinstance(states, TensorDictBase):
            raise TypeError(
                f"initial states must be a TensorDict of batch size [N], got "
                f"{type(states).__name__}"
            )
        if states.batch_dims != 1 or states.batch_size[0] < 1:
            raise ValueError(
                f"initial states must be a TensorDict of batch size [N] with N >= 1, got "
                f"batch size {tuple(states.batch_size)}; stack the states along one dim"
            )
        self.states = states
        self.generator = torch.Generator()
        self.manual_seed(seed)

    def __len__(self) -> int:
        return self.states.batch_size[0]

    def manual_seed(self, seed: int) -> InitialStates:
        self.generator.manual_seed(int(seed))
        return self

    def sample(self, batch_size: torch.Size) -> TensorDictBase:
        """``batch_size`` states drawn from :attr:`states` (a copy)."""
        batch_size = torch.Size(batch_size)
        n = math.prod(batch_size)
        rows = torch.randint(len(self), (n,), generator=self.generator)
        drawn = self.states[rows.to(self.states.device or "cpu")]
        return drawn.reshape(batch_size) if len(batch_size) else drawn[0]


class SampledReset:
    """Mixin of the world models: ``reset()`` without roots draws them from
    :attr:`initial_states` (``None``: reset needs roots and says how to give a source)."""

    initial_states: InitialStates | None = None

    def set_initial_states(self, states, *, seed: int = 0):
        """Draw the roots of a ``reset()`` without states from ``states`` (a TensorDict
        ``[N]`` or an :class:`InitialStates`; ``None`` removes the source); returns self."""
        if states is not None and not isinstance(states, InitialStates):
            states = InitialStates(states, seed=seed)
        self.initial_states = states
        return self

    def _roots(
        self, tensordict: TensorDictBase | None, key: NestedKey, needs: str
    ) -> TensorDictBase:
        """``tensordict`` if it holds ``key``, else states drawn for its batch size
        (the model's batch size for None); ``needs`` says what reset reads."""
        if tensordict is not None and key in tensordict.keys(True, True):
            return tensordict
        if self.initial_states is None:
            raise KeyError(
                f"{type(self).__name__}.reset needs {needs}, or a source of initial "
                "states to draw them from: pass initial_states= (a TensorDict of states "
                "[N]) or call set_initial_states(states)"
            )
        batch = self.batch_size if tensordict is None else tensordict.batch_size
        drawn = self.initial_states.sample(batch)
        if key not in drawn.keys(True, True):
            raise KeyError(
                f"the initial states of {type(self).__name__} hold no {key!r}; its reset "
                f"needs {needs}"
            )
        return drawn

    def _set_seed(self, seed: int | None) -> None:
        if self.initial_states is not None and seed is not None:
            self.initial_states.manual_seed(seed)
