"""The frozen base policy the reasoner refines: a registered policy or ``module:factory``.

Examples:
    >>> from vlar_torchrl.components import BasePolicySpec
    >>> BasePolicySpec("expert", {"noise_std": 0.1}).build("reach").task
    'reach-v3'
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from vlar_torchrl.policies.registry import (
    POLICIES,
    check_policy_args,
    factory_env_requirements,
    load_policy_factory,
)

__all__ = ["BasePolicySpec"]


@dataclass
class BasePolicySpec:
    """``load_policy_factory(policy)(task, env, **args)``.

    Attributes:
        policy: a name of :data:`~vlar_torchrl.policies.POLICIES` or an import path
            ``package.module:factory``.
        args: keyword arguments of the factory.
    """

    policy: str = "drifting-expert"
    args: dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def choices() -> tuple[str, ...]:
        """The registered policy names (any ``module:factory`` path works too)."""
        return tuple(sorted(POLICIES))

    def validate(self) -> None:
        """An unknown name or path, and options its factory cannot take (unknown or
        missing ones, wrong types: :func:`~vlar_torchrl.policies.check_policy_args`)."""
        factory = load_policy_factory(self.policy)
        check_policy_args(factory, self.args, self.policy, f"the args of policy {self.policy!r}")

    def factory(self):
        return load_policy_factory(self.policy)

    def env_requirements(self) -> dict:
        """What the base policy's factory declares it needs from the env."""
        return factory_env_requirements(self.factory(), self.args)

    def build(self, task: str, env=None):
        return self.factory()(task, env, **self.args)
