"""World models of the reasoner: the simulator, or a trained model's folder.

Examples:
    >>> from vlar_torchrl.components import WorldModelSpec
    >>> WorldModelSpec.choices()
    ('simulator', 'state-ensemble')
    >>> WorldModelSpec.from_dict({"type": "simulator", "imagine_frames": True})
    SimulatorWorldModelSpec(type='simulator', imagine_frames=True, pool_size=None)
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from vlar_torchrl.envs import make_env
from vlar_torchrl.world_models import SimulatorWorldModel, load_world_model

from .base import ComponentSpec

__all__ = [
    "SimulatorWorldModelSpec",
    "StateEnsembleWorldModelSpec",
    "WorldModelSpec",
    "world_model_spec_for",
]

IMAGE_KEY = ("observation", "image")


@dataclass
class WorldModelSpec(ComponentSpec):
    """A world model: ``build(task, env, chunk_size=)`` returns a ``ModelBasedEnvBase``
    with batch size ``()``."""

    kind = "world model"

    def build(self, task: str, env=None, *, chunk_size: int | None = None):
        raise NotImplementedError

    def env_requirements(self) -> dict:
        """What the evaluation env must provide (:class:`~vlar_torchrl.envs.MetaWorldConfig`
        fields) for the planner to start from its states."""
        return {}

    @property
    def is_simulator(self) -> bool:
        return False


@WorldModelSpec.register_subclass("simulator")
@dataclass
class SimulatorWorldModelSpec(WorldModelSpec):
    """Exact Meta-World branches (:class:`~vlar_torchrl.world_models.SimulatorWorldModel`),
    started from the env's ``"sim_state"``.

    Attributes:
        imagine_frames: each branch renders its camera frame (at the evaluation env's image
            size), so the planner records the imagined frames; one render per branch step.
        pool_size: envs kept, one per scene searched (``None``: one per env of the
            evaluation env's batch).
    """

    imagine_frames: bool = False
    pool_size: int | None = None

    def validate(self) -> None:
        if self.pool_size is not None and self.pool_size < 1:
            raise ValueError(f"pool_size must be >= 1 or null, got {self.pool_size}")

    @property
    def is_simulator(self) -> bool:
        return True

    def env_requirements(self) -> dict:
        return {"return_sim_state": True}

    def build(self, task: str, env=None, *, chunk_size: int | None = None):
        frame = {}
        if self.imagine_frames and env is not None and IMAGE_KEY in env.observation_spec.keys(True):
            frame["image_size"] = int(env.observation_spec[IMAGE_KEY].shape[-1])
        # a partial of a module-level function, not a local one: the reasoner pickles,
        # as TorchRL's multiprocess collectors need
        world_env = functools.partial(
            make_env,
            task,
            render=self.imagine_frames,
            **frame,
            return_sim_state=True,
            terminate_on_success=True,
            steps_after_success=0,
        )
        pool = self.pool_size
        if pool is None:
            # a pool of one env per episode being searched (each stays on its episode's scene)
            pool = 1 if env is None else max(1, env.batch_size.numel())
        model = SimulatorWorldModel(world_env, pool_size=pool)
        if chunk_size is not None:
            if chunk_size < 1:
                raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
            # SimulatorWorldModel(chunk_size=) reads the single action's spec from `env`,
            # which a factory (the pool) does not have: the same, from the pool's env
            single = model.world_model.env.action_spec
            model.action_spec = single.expand(chunk_size, *single.shape).clone().to(model.device)
            model.chunk_size = chunk_size
        return model


@WorldModelSpec.register_subclass("state-ensemble")
@dataclass
class StateEnsembleWorldModelSpec(WorldModelSpec):
    """A trained :class:`~vlar_torchrl.world_models.StateEnsembleWorldModel` (``vlar train
    world-model``) from the folder ``path``."""

    path: str

    def build(self, task: str, env=None, *, chunk_size: int | None = None):
        return load_world_model(self.path)  # its clear errors for a missing or foreign folder


def world_model_spec_for(name: str, *, imagine_frames: bool = False) -> WorldModelSpec:
    """The spec of the ``reasoner`` policy's ``"world_model"`` option: ``"simulator"``, or
    the folder of a trained state ensemble (whose loading reports a folder that holds
    none)."""
    if name == "simulator":
        return SimulatorWorldModelSpec(imagine_frames=imagine_frames)
    return StateEnsembleWorldModelSpec(path=name)
