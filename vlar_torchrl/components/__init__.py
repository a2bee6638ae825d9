"""Typed, registered configs of the reasoner's components, each with ``build()``.

One module per kind; each choice is a dataclass registered by name on its kind
(:mod:`~vlar_torchrl.components.base`, LeRobot's ``register_subclass`` idea), read from
JSON strictly (an unknown key or a wrong type is a ``ValueError`` naming it):

* world model (:class:`WorldModelSpec`): ``simulator``, ``state-ensemble`` (folder);
* value (:class:`ValueSpec`): ``oracle``, ``progress`` (folder), ``success``;
* planner (:class:`PlannerSpec`): ``horizon`` (the default), ``paper`` (Algorithm 1),
  ``best-of-n``, ``cem``, ``mppi``;
* proposal (:class:`ProposalSpec`, of ``paper`` and ``best-of-n``): ``kde``, ``gaussian``;
* base policy (:class:`BasePolicySpec`): a registered policy or ``module:factory``, and
  its arguments.

:class:`ReasonerSpec` composes them with the reasoner's options (``alpha``,
``search_every``, ``chunk_size``) and builds the reasoner: ``spec.build(task, env)``.
The ``reasoner`` policy's JSON options (``vlar eval --policy reasoner --policy-args``)
are translated into a spec (:mod:`~vlar_torchrl.components.policy_args`).

Examples:
    >>> from vlar_torchrl import components
    >>> components.choices()["planner"]
    ('best-of-n', 'cem', 'horizon', 'mppi', 'paper')
    >>> spec = components.ReasonerSpec(
    ...     planner=components.PaperPlannerSpec(proposal=components.GaussianProposalSpec(0.2)))
    >>> spec.planner.proposal
    GaussianProposalSpec(type='gaussian', std=0.2)
"""

from __future__ import annotations

from .base import ComponentSpec, decode, decode_dataclass
from .base_policy import BasePolicySpec
from .planner import (
    BestOfNPlannerSpec,
    CEMPlannerSpec,
    HorizonPlannerSpec,
    MPPIPlannerSpec,
    PaperPlannerSpec,
    PlannerSpec,
)
from .policy_args import ReasonerPolicyArgs, make_reasoner_policy
from .prior import PriorSpec, load_prior
from .proposal import GaussianProposalSpec, KDEProposalSpec, ProposalSpec
from .spec import ReasonerSpec, make_reasoner_from_spec
from .value import (
    OracleValueSpec,
    ProgressValueSpec,
    SuccessValueSpec,
    ValueSpec,
)
from .world_model import (
    SimulatorWorldModelSpec,
    StateEnsembleWorldModelSpec,
    WorldModelSpec,
)

__all__ = [
    "KINDS",
    "BasePolicySpec",
    "BestOfNPlannerSpec",
    "CEMPlannerSpec",
    "ComponentSpec",
    "GaussianProposalSpec",
    "HorizonPlannerSpec",
    "KDEProposalSpec",
    "MPPIPlannerSpec",
    "OracleValueSpec",
    "PaperPlannerSpec",
    "PlannerSpec",
    "PriorSpec",
    "ProgressValueSpec",
    "ProposalSpec",
    "ReasonerPolicyArgs",
    "ReasonerSpec",
    "SimulatorWorldModelSpec",
    "StateEnsembleWorldModelSpec",
    "SuccessValueSpec",
    "ValueSpec",
    "WorldModelSpec",
    "choices",
    "decode",
    "decode_dataclass",
    "load_prior",
    "make_reasoner_from_spec",
    "make_reasoner_policy",
]

#: the registered kinds of component, by the name of the reasoner spec's field
KINDS = {
    "world_model": WorldModelSpec,
    "value": ValueSpec,
    "planner": PlannerSpec,
    "proposal": ProposalSpec,
}


def choices() -> dict[str, tuple[str, ...]]:
    """The registered names of each kind (``base_policy``: the registered policies)."""
    return {
        **{name: kind.choices() for name, kind in KINDS.items()},
        "base_policy": BasePolicySpec.choices(),
    }
