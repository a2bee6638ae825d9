"""What the horizon search checks of its parts when it is built, with the fix named.

:class:`~vlar_torchrl.search.horizon.HorizonPlanner` runs a rollout policy inside a world
model, which must read what the model produces: a mismatch is refused here, before the
first search, rather than failing deep inside one.

Example:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from vlar_torchrl.search.horizon_checks import check_rollout_policy
    >>> policy = TensorDictModule(torch.nn.Identity(), [("observation", "image")], ["action"])
    >>> check_rollout_policy(policy, object(), [("observation", "state")])
    Traceback (most recent call last):
    ...
    ValueError: the rollout policy reads [('observation', 'image')], ...
"""

from __future__ import annotations

import torch

from .base import unravel

__all__ = ["check_rollout_policy", "correction_mask"]


def check_rollout_policy(rollout_policy, world_model, provided) -> None:
    """Refuse a rollout policy that reads an entry none of ``provided`` (the world model's
    state, its non-tensor entries, the context copied from the root) nor imagine()'s step
    counter supplies."""
    have = {unravel(k) for k in provided} | {("step_count",)}  # imagine() counts steps
    missing = [k for k in rollout_policy.in_keys if unravel(k) not in have]
    if missing:
        raise ValueError(
            f"the rollout policy reads {missing}, which the world model "
            f"({type(world_model).__name__}) does not produce: give a rollout policy that "
            "reads the world model's state (e.g. a state policy distilled from the base: "
            'the reasoner\'s "rollout_policy" option), or a world model that predicts '
            'those inputs (a rendering simulator: "imagine_frames": true)'
        )


def correction_mask(config, action_dim: int) -> torch.Tensor:
    """``[A]``: the action dims a correction moves (``config.correction_dims``, or all),
    refusing a dim outside the action."""
    dims = torch.zeros(action_dim, dtype=torch.bool)
    chosen = range(action_dim) if config.correction_dims is None else config.correction_dims
    for d in chosen:
        if not 0 <= int(d) < action_dim:
            raise ValueError(
                f"correction_dims {config.correction_dims} index an action of {action_dim} dims"
            )
        dims[int(d)] = True
    return dims
