""":class:`ReasonerSpec`: a whole reasoner as one typed config, built by ``build(task, env)``.

Examples:
    >>> import json
    >>> from dataclasses import asdict
    >>> from vlar_torchrl.components import ReasonerSpec
    >>> from vlar_torchrl.envs import make_batched_env, MetaWorldConfig
    >>> spec = ReasonerSpec.from_dict({
    ...     "alpha": 0.5,
    ...     "planner": {"type": "horizon", "horizon": {"horizon": 2, "continuation": 2,
    ...                 "num_children": 3, "num_expansions": 1, "max_depth": 1}},
    ... })
    >>> spec.base, spec.world_model.type, spec.value.type
    (BasePolicySpec(policy='drifting-expert', args={}), 'simulator', 'oracle')
    >>> ReasonerSpec.from_dict(json.loads(json.dumps(asdict(spec)))) == spec
    True
    >>> env = make_batched_env("reach", 1, MetaWorldConfig(render=False, **spec.env_requirements()))
    >>> env.rollout(2, spec.build("reach", env))["action"].shape
    torch.Size([1, 2, 4])
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from vlar_torchrl.reasoner import ReasonerConfig, VLAReasoner
from vlar_torchrl.search import MCTSConfig

from .base import decode_dataclass
from .base_policy import BasePolicySpec
from .planner import HorizonPlannerSpec, PlannerSpec
from .prior import PriorSpec
from .value import OracleValueSpec, ValueSpec
from .world_model import SimulatorWorldModelSpec, WorldModelSpec

__all__ = ["ReasonerSpec", "make_reasoner_from_spec"]


@dataclass
class ReasonerSpec:
    """A :class:`~vlar_torchrl.reasoner.VLAReasoner` from typed component configs.

    Attributes:
        base: the frozen base policy.
        world_model: where the search imagines (default: the simulator).
        value: what scores its leaves (default: the simulator's reward).
        planner: the search (default: the horizon search).
        prior: the KDE prior, for the ``kde`` proposal and the horizon search's ``"kde"``
            corrections (loaded, and so checked, by the planners that use it).
        alpha: injection strength of eq. 1 (``None``: the planner's default, 0 for the
            horizon search, the paper's 0.6 for the others).
        search_every: run the search at every m-th decision.
        chunk_size: H for a base policy writing chunks of H actions under
            ``("vla_action", "chunk")``: the search refines whole chunks (one world-model
            step each; a prior fitted on a dataset is fitted on chunks). Planners of single
            steps (``horizon``, ``cem``, ``mppi``) refuse it.
    """

    base: BasePolicySpec = field(default_factory=BasePolicySpec)
    world_model: WorldModelSpec = field(default_factory=SimulatorWorldModelSpec)
    value: ValueSpec = field(default_factory=OracleValueSpec)
    planner: PlannerSpec = field(default_factory=HorizonPlannerSpec)
    prior: PriorSpec | None = None
    alpha: float | None = None
    search_every: int = 1
    chunk_size: int | None = None

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ReasonerSpec:
        """The spec of a JSON object (``asdict`` of a spec, parsed JSON): an unknown key or
        a value of the wrong type is a ``ValueError`` naming it, before anything is built."""
        return decode_dataclass(cls, data, label="the reasoner spec")

    def to_dict(self) -> dict[str, Any]:
        """``dataclasses.asdict(self)``: JSON-ready once tuples become lists."""
        return asdict(self)

    def reasoner_config(self) -> ReasonerConfig:
        return ReasonerConfig(
            alpha=self.planner.default_alpha if self.alpha is None else self.alpha,
            search_every=self.search_every,
            chunk_size=self.chunk_size,
            search=self.planner.search_config() or MCTSConfig(),
        )

    def validate(self) -> None:
        """Every check that needs nothing built: each component's options, and the pairs
        that cannot work together."""
        self.reasoner_config().validate()
        for part in (self.base, self.world_model, self.value, self.planner, self.prior):
            if part is not None:
                part.validate()
        self.value.check_world_model(self.world_model)
        if self.chunk_size is not None and not self.planner.accepts_chunks:
            chunked = [n for n, c in PlannerSpec.get_known_choices().items() if c.accepts_chunks]
            why = (
                "holds a correction over single steps (its horizon replaces the chunk)"
                if self.planner.type == "horizon"
                else "plans single actions"
            )
            raise ValueError(
                f"chunk_size is for the planners of whole chunks ({', '.join(sorted(chunked))}); "
                f"the {self.planner.type} planner {why}"
            )

    def env_requirements(self) -> dict:
        """What the evaluation env must provide: what the base policy needs, the exact
        states of the simulator world model, camera frames for a world model or value
        that reads them (:class:`~vlar_torchrl.envs.MetaWorldConfig` fields)."""
        return {
            **self.base.env_requirements(),
            **self.world_model.env_requirements(),
            **self.value.env_requirements(),
        }

    def check_env(self, env) -> None:
        if env is None:
            return
        if self.world_model.env_requirements().get("return_sim_state") and (
            "sim_state" not in env.observation_spec.keys(True, True)
        ):
            raise ValueError(
                "the reasoner's simulator world model starts from the env's exact state, but "
                "the env does not write 'sim_state': build it with return_sim_state=True "
                "(vlar eval does this for the reasoner)"
            )

    def build(self, task: str, env=None) -> VLAReasoner:
        """The reasoner for ``task`` around the evaluation env ``env`` (batched; ``None``
        for a pool of one simulator env). It keeps this spec and ``task``
        (``.reasoner_spec``, ``.task``; not ``.spec``, which TorchRL's collectors read as
        the policy's output spec), so ``save_pretrained`` saves it whole."""
        self.validate()
        self.check_env(env)
        base_policy = self.base.build(task, env)
        model = self.world_model.build(task, env, chunk_size=self.chunk_size)
        scorer = self.value.build(model, self.world_model)
        in_model = self.planner.policy_in_model(task, base_policy)
        planner = self.planner.build(
            model, scorer, in_model, self.prior, chunk_size=self.chunk_size
        )
        reasoner = VLAReasoner(base_policy, config=self.reasoner_config(), planner=planner)
        # what it was built from, so that it saves whole (VLAReasoner.save_pretrained)
        reasoner.reasoner_spec, reasoner.task = self, task
        return reasoner


def make_reasoner_from_spec(task: str, env=None, **spec):
    """Policy factory of a :class:`ReasonerSpec` given as JSON: ``vlar eval --policy
    vlar_torchrl.components:make_reasoner_from_spec --policy-args SPEC_JSON``."""
    return ReasonerSpec.from_dict(spec).build(task, env)


make_reasoner_from_spec.env_requirements = lambda spec: ReasonerSpec.from_dict(
    spec
).env_requirements()
