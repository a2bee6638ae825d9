"""Values of the reasoner: the simulator's reward, a trained progress value, or the world
model's predicted success alone.

Examples:
    >>> from vlar_torchrl.components import ValueSpec
    >>> ValueSpec.choices()
    ('oracle', 'progress', 'success')
    >>> ValueSpec.from_dict("oracle")
    OracleValueSpec(type='oracle', reward_scale=10.0)
"""

from __future__ import annotations

from dataclasses import dataclass

from vlar_torchrl.policies.registry import reads_frames
from vlar_torchrl.values import OracleRewardValue, PredictedSuccessValue, ProgressValue

from .base import ComponentSpec

__all__ = [
    "OracleValueSpec",
    "ProgressValueSpec",
    "SuccessValueSpec",
    "ValueSpec",
]


@dataclass
class ValueSpec(ComponentSpec):
    """A value: ``build(world_model, world_model_spec)`` returns a TensorDict module writing
    ``"state_value"`` from the world model's observations."""

    kind = "value"

    def build(self, world_model, world_model_spec=None):
        raise NotImplementedError

    def env_requirements(self) -> dict:
        return {}

    def check_world_model(self, world_model_spec) -> None:
        """Refuse a world model this value cannot read (before anything is built)."""


@ValueSpec.register_subclass("oracle")
@dataclass
class OracleValueSpec(ValueSpec):
    """The simulator's shaped reward (:class:`~vlar_torchrl.values.OracleRewardValue`),
    scaled by ``reward_scale``; it needs the simulator world model."""

    reward_scale: float = 10.0

    def check_world_model(self, world_model_spec) -> None:
        if not world_model_spec.is_simulator:
            raise ValueError(
                "the oracle value reads the simulator's reward, which a learned world model "
                'does not predict; pass a trained value ("value": FOLDER)'
            )

    def build(self, world_model, world_model_spec=None):
        return OracleRewardValue(reward_scale=self.reward_scale)


@ValueSpec.register_subclass("progress")
@dataclass
class ProgressValueSpec(ValueSpec):
    """A trained :class:`~vlar_torchrl.values.ProgressValue` (``vlar train value``, state
    or image input) from the folder ``path``."""

    path: str

    def env_requirements(self) -> dict:
        return {"render": True} if reads_frames(self.path) else {}

    def build(self, world_model, world_model_spec=None):
        return ProgressValue.from_pretrained(self.path).eval()


@ValueSpec.register_subclass("success")
@dataclass
class SuccessValueSpec(ValueSpec):
    """The world model's predicted success alone
    (:class:`~vlar_torchrl.values.PredictedSuccessValue`): the search's ablation of its
    value, on any world model that predicts success (all of them do)."""

    def build(self, world_model, world_model_spec=None):
        return PredictedSuccessValue()
