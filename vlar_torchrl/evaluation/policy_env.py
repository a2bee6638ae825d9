"""The env a policy runs on: an env config with what the policy factory declares it needs.

Both the runner (``results.json``'s ``env_used``) and the backends' workers (the envs they
build) use :func:`policy_env_config`, so it lives in neither.

Examples:
    >>> from vlar_torchrl.envs import MetaWorldConfig
    >>> def factory(task, env, **kwargs): ...
    >>> factory.env_requirements = {"render": False}
    >>> policy_env_config(MetaWorldConfig(render=True), factory).render
    False
"""

from __future__ import annotations

import dataclasses

from vlar_torchrl.policies.registry import factory_env_requirements

__all__ = ["policy_env_config"]


def policy_env_config(env, factory, kwargs: dict | None = None):
    """``env`` (any benchmark's env config dataclass, :class:`MetaWorldConfig` by default)
    with what the policy factory declares it needs switched on (exact states for a
    simulator world model, images for a visuomotor policy).

    ``factory.env_requirements`` is a dict of env config fields, or a function of the
    factory's ``kwargs`` returning one (a wrapper whose needs depend on the policy it
    wraps); a field the env config lacks is a ``ValueError`` naming it."""
    required = factory_env_requirements(factory, kwargs)
    unknown = set(required) - {f.name for f in dataclasses.fields(env)}
    if unknown:
        raise ValueError(
            f"policy factory requires unknown env options {sorted(unknown)} (not options "
            f"of {type(env).__name__})"
        )
    return dataclasses.replace(env, **required)
