"""Planners of the reasoner: the horizon search (the default), Algorithm 1 as written
(``paper``), best-of-N re-ranking, and TorchRL's CEM and MPPI.

Examples:
    >>> from vlar_torchrl.components import PlannerSpec
    >>> PlannerSpec.choices()
    ('best-of-n', 'cem', 'horizon', 'mppi', 'paper')
    >>> spec = PlannerSpec.from_dict({"type": "paper", "search": {"max_depth": 1},
    ...                               "proposal": {"type": "gaussian"}})
    >>> spec.search.max_depth, spec.proposal.std
    (1, 0.1)
    >>> PlannerSpec.from_dict({"type": "best-of-n", "n": 4}).search_config().num_children
    4
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vlar_torchrl.search import MCTSConfig, MCTSPlanner
from vlar_torchrl.search.horizon import HorizonConfig, HorizonPlanner
from vlar_torchrl.search.mpc import MPCConfig, MPCPlanner

from .base import ComponentSpec
from .base_policy import BasePolicySpec
from .prior import PriorSpec
from .proposal import GaussianProposalSpec, KDEProposalSpec, ProposalSpec

__all__ = [
    "BestOfNPlannerSpec",
    "CEMPlannerSpec",
    "HorizonPlannerSpec",
    "MPPIPlannerSpec",
    "PaperPlannerSpec",
    "PlannerSpec",
]


@dataclass
class PlannerSpec(ComponentSpec):
    """A planner of :class:`~vlar_torchrl.reasoner.VLAReasoner`: ``build(world_model,
    value, base_policy, prior, chunk_size=)`` returns a
    :class:`~vlar_torchrl.search.Planner` (``search(roots)``, ``empty_stats``,
    ``state_keys``, ``action_shape``, ``world_model``, ``acts_by``, ``default_alpha``)
    writing :class:`~vlar_torchrl.search.SearchStats`; docs/extending.md adds one."""

    kind = "planner"

    #: whether it plans whole chunks of a chunked base policy (``chunk_size``)
    accepts_chunks = False
    #: eq. 1's alpha when the reasoner's is not given: the paper's 0.6
    default_alpha = 0.6

    def build(
        self,
        world_model,
        value,
        base_policy,
        prior: PriorSpec | None,
        *,
        chunk_size: int | None = None,
    ):
        raise NotImplementedError

    def search_config(self) -> MCTSConfig | None:
        """The MCTS options the planner runs (``ReasonerConfig.search``), if any."""
        return None

    def policy_in_model(self, task: str, base_policy):
        """The policy :meth:`build` gets as ``base_policy``: the one that acts inside the
        world model, where the planner runs one (the base itself, unless overridden)."""
        return base_policy


@PlannerSpec.register_subclass("horizon")
@dataclass
class HorizonPlannerSpec(PlannerSpec):
    """Corrections held for H closed-loop steps of the base, leaves continued by the base
    (:class:`~vlar_torchrl.search.horizon.HorizonPlanner`); the reasoner's ``prior`` is
    loaded (and so checked) when given, though the search's directions do not draw on
    it."""

    horizon: HorizonConfig = field(default_factory=HorizonConfig)
    #: the policy that acts inside the world model (the held correction's closed loop and
    #: the continuation); ``None``: the base policy. A world model that does not produce
    #: the base's inputs (a state model, or the simulator without frames, under a
    #: visuomotor base) needs one that reads what it does produce: a state policy
    #: distilled from the base's own rollouts (``vlar collect --policy BASE --keep all``,
    #: then ``vlar train policy --policy.no-use-image`` on them: the actions it learns
    #: are the base's)
    rollout_policy: BasePolicySpec | None = None

    #: the executed action is ``a_VLA + (1 - alpha) c``: the corrections' norms already
    #: set the step away from the base (docs/algorithm.md, "The horizon search")
    default_alpha = 0.0

    def validate(self) -> None:
        self.horizon.validate()
        if self.rollout_policy is not None:
            self.rollout_policy.validate()

    def policy_in_model(self, task: str, base_policy):
        if self.rollout_policy is None:
            return base_policy
        return self.rollout_policy.build(task)

    def build(self, world_model, value, base_policy, prior, *, chunk_size=None):
        if prior is not None:
            prior.build()  # a missing or broken prior is reported, as before
        return HorizonPlanner(world_model, value, self.horizon, rollout_policy=base_policy)


class _TreeSpec(PlannerSpec):
    """What the specs of Algorithm 1's tree share: an MCTSPlanner of their
    ``search_config()``, its children from their ``proposal``, chunks planned whole."""

    accepts_chunks = True

    def validate(self) -> None:
        self.search_config().validate()
        self.proposal.validate()

    def build(self, world_model, value, base_policy, prior, *, chunk_size=None):
        children = self.proposal.build(world_model, prior, chunk_size=chunk_size)
        return MCTSPlanner(world_model, value, self.search_config(), prior=children)


@PlannerSpec.register_subclass("paper")
@dataclass
class PaperPlannerSpec(_TreeSpec):
    """Algorithm 1 as written (:class:`~vlar_torchrl.search.MCTSPlanner`): one control
    step (or one chunk) per edge, children from ``proposal``."""

    search: MCTSConfig = field(default_factory=MCTSConfig)
    proposal: ProposalSpec = field(default_factory=KDEProposalSpec)

    def search_config(self) -> MCTSConfig:
        return self.search


@PlannerSpec.register_subclass("best-of-n")
@dataclass
class BestOfNPlannerSpec(_TreeSpec):
    """Best-of-N re-ranking (V-GPS, RoboMonkey): ``n`` candidates around the base
    policy's action (its own among them), one step each, the best by value; Algorithm 1's
    tree with ``max_depth=1`` and ``num_children=n``.

    Attributes:
        n: candidates per decision.
        num_samples: draws they are chosen from (the KDE's Top-k; ``None``: ``n``).
        proposal: where the candidates come from (default: Gaussian noise).
        seed: seed of the draws.
    """

    n: int = 8
    num_samples: int | None = None
    proposal: ProposalSpec = field(default_factory=GaussianProposalSpec)
    seed: int = 0

    def search_config(self) -> MCTSConfig:
        samples = self.n if self.num_samples is None else self.num_samples
        return MCTSConfig(num_samples=samples, num_children=self.n, max_depth=1, seed=self.seed)


@PlannerSpec.register_subclass("cem")
@dataclass
class CEMPlannerSpec(PlannerSpec):
    """TorchRL's ``CEMPlanner`` on the same world model and value, warm-started at the
    base policy's action (:class:`~vlar_torchrl.search.mpc.MPCPlanner`); no prior."""

    mpc: MPCConfig = field(default_factory=lambda: MPCConfig(method="cem"))

    def validate(self) -> None:
        name = self.choice_name()
        if self.mpc.method != name:
            raise ValueError(f"planner={name!r} but mpc.method={self.mpc.method!r}")
        self.mpc.validate()

    def build(self, world_model, value, base_policy, prior, *, chunk_size=None):
        return MPCPlanner(world_model, value, self.mpc)


@PlannerSpec.register_subclass("mppi")
@dataclass
class MPPIPlannerSpec(CEMPlannerSpec):
    """TorchRL's ``MPPIPlanner``, otherwise as ``cem``."""

    mpc: MPCConfig = field(default_factory=lambda: MPCConfig(method="mppi"))
