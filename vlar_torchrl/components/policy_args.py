"""The ``reasoner`` policy: its JSON options (``vlar eval --policy reasoner --policy-args``),
checked and translated into a :class:`~vlar_torchrl.components.ReasonerSpec`.

The options are the fields of :class:`ReasonerPolicyArgs`; an unknown key, at the top
or inside ``search``, ``horizon`` or ``mpc``, and a value of the wrong type are a
``ValueError`` naming the key and listing the valid ones, before any env or model is
built. :func:`make_reasoner_policy` (also importable as
``vlar_torchrl.policies.simulated_reasoner.make_simulated_reasoner``) is the factory.

Examples:
    >>> import tempfile, torch
    >>> from vlar_torchrl.components import ReasonerPolicyArgs, make_reasoner_policy
    >>> from vlar_torchrl.envs import make_batched_env, MetaWorldConfig
    >>> from vlar_torchrl.prior import KDEPrior
    >>> prior_dir = tempfile.mkdtemp() + "/prior"
    >>> KDEPrior(torch.rand(300, 4) * 2 - 1).save_pretrained(prior_dir)
    >>> env = make_batched_env("reach", 2, MetaWorldConfig(render=False, return_sim_state=True))
    >>> policy = make_reasoner_policy("reach", env, prior=prior_dir, planner="paper",
    ...     search={"num_samples": 32, "num_children": 4, "max_depth": 1})
    >>> env.rollout(2, policy)["action"].shape
    torch.Size([2, 2, 4])
    >>> args = {"planner": "paper", "proposal": "gaussian", "alpha": 0.5}
    >>> spec = ReasonerPolicyArgs.from_dict(args).to_spec()
    >>> spec.planner.type, spec.planner.proposal, spec.alpha
    ('paper', GaussianProposalSpec(type='gaussian', std=0.1), 0.5)
    >>> ReasonerPolicyArgs.from_dict({"alpah": 0.5})
    Traceback (most recent call last):
    ...
    ValueError: unknown option 'alpah' of the reasoner policy: the valid ones are prior, ...
    >>> ReasonerPolicyArgs.from_dict({"search": {"max_depth": 1}})
    Traceback (most recent call last):
    ...
    ValueError: search options are the paper planner's (Algorithm 1's tree): name it with ...
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from vlar_torchrl.policies.registry import reasoner_env_requirements
from vlar_torchrl.search import MCTSConfig
from vlar_torchrl.search.horizon import HorizonConfig
from vlar_torchrl.search.mpc import MPC_METHODS, MPCConfig

from .base import decode, decode_dataclass
from .base_policy import BasePolicySpec
from .planner import (
    CEMPlannerSpec,
    HorizonPlannerSpec,
    MPPIPlannerSpec,
    PaperPlannerSpec,
    PlannerSpec,
)
from .prior import PriorSpec
from .proposal import GaussianProposalSpec, KDEProposalSpec
from .spec import ReasonerSpec
from .value import (
    OracleValueSpec,
    ProgressValueSpec,
    SuccessValueSpec,
    ValueSpec,
)
from .world_model import world_model_spec_for

__all__ = ["ReasonerPolicyArgs", "make_reasoner_policy"]

PLANNERS = ("horizon", "paper", *MPC_METHODS)
PROPOSALS = ("kde", "gaussian")


@dataclass
class ReasonerPolicyArgs:
    """The options of the ``reasoner`` policy factory.

    Attributes:
        prior: a saved prior folder, or a LeRobot dataset folder to fit one from.
        base: the base policy, a registered name or ``module:factory``.
        base_args: keyword arguments of the base policy's factory.
        alpha: injection strength of eq. 1 (``None``: 0 for the horizon search, whose
            corrections' norms set its step away from the base; the paper's 0.6 for the
            other planners).
        search_every: run the search at every m-th step.
        chunk_size: H for a base policy writing chunks of H actions under
            ``("vla_action", "chunk")``: Algorithm 1's tree (``"paper"``) refines whole
            chunks, on a simulator stepping chunks and a prior over chunks.
        search: fields of :class:`~vlar_torchrl.search.MCTSConfig` (``num_children``...).
        per_task_prior: when fitting from a dataset, one KDE per instruction.
        value: ``"oracle"`` (the simulator's shaped reward), the folder of a trained
            :class:`~vlar_torchrl.values.ProgressValue` (``vlar train value``, state or
            image), or ``"success"``: 1 where the world model predicts
            success, else 0 (:class:`~vlar_torchrl.values.PredictedSuccessValue`, the
            ablation of the value).
        world_model: ``"simulator"`` (exact Meta-World branches) or the folder of a
            trained :class:`~vlar_torchrl.world_models.StateEnsembleWorldModel`
            (``vlar train world-model``); the oracle value needs the simulator.
        imagine_frames: the simulator world model renders each branch's camera frame
            (at the evaluation env's image size), so the planner records the imagined
            frames of the search and the logs show them. It costs one render per branch
            step.
        planner: ``"horizon"`` (the default: corrections held for H closed-loop steps of
            the base, leaves continued by the base, ``horizon`` options, see
            :class:`~vlar_torchrl.search.horizon.HorizonConfig`), ``"paper"``
            (Algorithm 1 as written, one control step per edge, ``search`` and
            ``proposal`` options, refused without it), or TorchRL's
            ``"cem"`` or ``"mppi"`` on the same world model and value (``mpc`` options,
            see :class:`~vlar_torchrl.search.mpc.MPCConfig`; ``prior`` is then unused).
        horizon: fields of :class:`~vlar_torchrl.search.horizon.HorizonConfig` for
            ``"horizon"`` (``horizon``, ``continuation``, ``num_children``...).
        proposal: the MCTS children: ``"kde"`` (eq. 2's Top-k of the prior) or
            ``"gaussian"`` (the proposal plus ``proposal_std`` Gaussian noise, see
            :class:`~vlar_torchrl.gaussian_proposal.GaussianProposal`). Best-of-N
            re-ranking is ``{"max_depth": 1, "num_children": N}`` with either.
        proposal_std: sigma of the Gaussian proposal.
        mpc: fields of :class:`~vlar_torchrl.search.mpc.MPCConfig` for ``"cem"``/``"mppi"``.
        rollout_policy: the policy that acts inside the world model for the horizon
            search (a registered name or ``module:factory``; ``None``: the base policy),
            e.g. ``"visuomotor"`` with ``rollout_policy_args {"path": DISTILLED}``, a
            state policy distilled from the base's rollouts, where the world model does
            not produce the base's inputs.
        rollout_policy_args: keyword arguments of its factory.
    """

    prior: str | None = None
    base: str = "drifting-expert"
    base_args: dict[str, Any] | None = None
    alpha: float | None = None
    search_every: int = 1
    chunk_size: int | None = None
    search: dict[str, Any] | None = None
    per_task_prior: bool = True
    value: str = "oracle"
    world_model: str = "simulator"
    imagine_frames: bool = False
    planner: str | None = None
    horizon: dict[str, Any] | None = None
    proposal: str | None = None
    proposal_std: float = 0.1
    mpc: dict[str, Any] | None = None
    rollout_policy: str | None = None
    rollout_policy_args: dict[str, Any] | None = None

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ReasonerPolicyArgs:
        """The options of a JSON object; each nested object (``search``, ``horizon``,
        ``mpc``) is checked against its config's fields."""
        args = decode_dataclass(cls, data, label="the reasoner policy")
        args.planner_name()  # the planner's and the proposal's names
        args.options()  # the nested options, by their fields
        return args

    def planner_name(self) -> str:
        """``"horizon"`` (the default), ``"paper"``, ``"cem"`` or ``"mppi"``."""
        planner = self.planner or "horizon"
        if planner not in PLANNERS:
            hint = ' (Algorithm 1\'s tree is "planner": "paper")' if planner == "mcts" else ""
            raise ValueError(
                f"planner must be 'horizon', 'paper', 'cem' or 'mppi', got {planner!r}{hint}"
            )
        paper_options = [name for name in ("search", "proposal") if getattr(self, name) is not None]
        if paper_options and planner != "paper":
            named = "" if self.planner is None else f"; the {planner} planner does not read them"
            raise ValueError(
                f"{' and '.join(paper_options)} options are the paper planner's (Algorithm 1's "
                f'tree){named}: name it with "planner": "paper", or drop them for the default '
                "horizon search"
            )
        proposal = self.proposal or "kde"
        if proposal not in PROPOSALS:
            raise ValueError(f"proposal must be 'kde' or 'gaussian', got {proposal!r}")
        return planner

    def options(self) -> tuple[MCTSConfig, HorizonConfig, MPCConfig]:
        """The ``search``, ``horizon`` and ``mpc`` options as configs (each given one is
        checked, whichever planner runs)."""
        planner = self.planner_name()
        search = decode(MCTSConfig, self.search or {}, "search")
        horizon = decode(HorizonConfig, self.horizon or {}, "horizon")
        method = planner if planner in MPC_METHODS else "cem"
        mpc = decode(MPCConfig, {"method": method, **(self.mpc or {})}, "mpc")
        horizon.validate()
        if self.search is not None:
            search.validate()
        if planner in MPC_METHODS and mpc.method != planner:
            raise ValueError(f"planner={planner!r} but mpc.method={mpc.method!r}")
        return search, horizon, mpc

    def planner_spec(self) -> PlannerSpec:
        planner = self.planner_name()
        search, horizon, mpc = self.options()
        if self.rollout_policy is not None and planner != "horizon":
            raise ValueError(
                f"rollout_policy is the horizon search's (it runs a policy inside the world "
                f"model); the {planner} planner does not: drop it or use planner 'horizon'"
            )
        if planner == "horizon":
            rollout = None
            if self.rollout_policy is not None:
                args = dict(self.rollout_policy_args or {})
                rollout = BasePolicySpec(policy=self.rollout_policy, args=args)
            return HorizonPlannerSpec(horizon=horizon, rollout_policy=rollout)
        if planner == "cem":
            return CEMPlannerSpec(mpc=mpc)
        if planner == "mppi":
            return MPPIPlannerSpec(mpc=mpc)
        if self.proposal == "gaussian":
            proposal = GaussianProposalSpec(std=self.proposal_std)
        else:
            proposal = KDEProposalSpec()
        return PaperPlannerSpec(search=search, proposal=proposal)

    def value_spec(self) -> ValueSpec:
        if self.value == "oracle":
            return OracleValueSpec(reward_scale=10.0)
        if self.value == "success":
            return SuccessValueSpec()
        return ProgressValueSpec(path=self.value)

    def to_spec(self) -> ReasonerSpec:
        """The typed spec these options describe."""
        return ReasonerSpec(
            base=BasePolicySpec(policy=self.base, args=dict(self.base_args or {})),
            world_model=world_model_spec_for(self.world_model, imagine_frames=self.imagine_frames),
            value=self.value_spec(),
            planner=self.planner_spec(),
            prior=None if self.prior is None else PriorSpec(self.prior, self.per_task_prior),
            alpha=self.alpha,
            search_every=self.search_every,
            chunk_size=self.chunk_size,
        )


def make_reasoner_policy(task: str, env=None, **policy_args):
    """Policy factory ``reasoner``: ``VLAReasoner(base, prior, world model, value)``, by
    default the drifting expert, the simulator, the oracle value and the horizon search.

    Args:
        task: the Meta-World task.
        env: the evaluation env (it must write ``"sim_state"``).
        policy_args: the options of :class:`ReasonerPolicyArgs`.
    """
    args = ReasonerPolicyArgs.from_dict(policy_args)
    if env is not None and "sim_state" not in env.observation_spec.keys(True, True):
        raise ValueError(
            "the reasoner's simulator world model starts from the env's exact state, but "
            "the env does not write 'sim_state': build it with return_sim_state=True "
            "(vlar eval does this for the reasoner)"
        )
    return args.to_spec().build(task, env)  # it remembers the spec: it saves whole


make_reasoner_policy.env_requirements = reasoner_env_requirements
