"""The :class:`~vlar_torchrl.components.ReasonerSpec` of a reasoner built by hand from its
parts (``VLAReasoner(base, planner=HorizonPlanner(...))``, as the README shows), so that
it saves whole as a reasoner built from a spec does (:func:`spec_of`).

Each part is read back as the spec that builds it: the scripted and drifting experts by
their options, the simulator world model (its env checked to be the one the spec's
simulator builds), the oracle value by its scale, the horizon search, Algorithm 1's tree
(a KDE or Gaussian proposal) by their configs; a learned part
(a saved world model, value, prior or visuomotor policy) is saved with its own
``save_pretrained`` into a folder the spec then names. A part none of these describes is
refused with a ``ValueError`` naming it and the fix (build the reasoner from a spec,
:class:`~vlar_torchrl.reasoner_io.SpecReasoner`), never saved as something else.

Example:
    >>> import functools, tempfile
    >>> from vlar_torchrl.envs import make_env
    >>> from vlar_torchrl.policies import DriftingExpert
    >>> from vlar_torchrl.reasoner import VLAReasoner
    >>> from vlar_torchrl.search.horizon import HorizonConfig, HorizonPlanner
    >>> from vlar_torchrl.values import OracleRewardValue
    >>> from vlar_torchrl.world_models import SimulatorWorldModel
    >>> base = DriftingExpert("reach", seed=2)
    >>> model = SimulatorWorldModel(functools.partial(make_env, "reach", render=False,
    ...     return_sim_state=True, terminate_on_success=True, steps_after_success=0))
    >>> planner = HorizonPlanner(
    ...     model, OracleRewardValue(), HorizonConfig(horizon=2), rollout_policy=base)
    >>> spec, task = spec_of(VLAReasoner(base, planner=planner), tempfile.mkdtemp())
    >>> task, spec.base.policy, spec.base.args["seed"], spec.planner.horizon.horizon
    ('reach-v3', 'drifting-expert', 2, 2)
"""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path

from vlar_torchrl.components import (
    BasePolicySpec,
    GaussianProposalSpec,
    HorizonPlannerSpec,
    KDEProposalSpec,
    OracleValueSpec,
    PaperPlannerSpec,
    PriorSpec,
    ProgressValueSpec,
    ReasonerSpec,
    SimulatorWorldModelSpec,
    StateEnsembleWorldModelSpec,
    SuccessValueSpec,
)

__all__ = ["spec_of"]

_FIX = "build the reasoner from a spec (SpecReasoner.from_spec(spec, task, env)) to save it"


def _refuse(what: str, part) -> ValueError:
    return ValueError(
        f"cannot save this reasoner whole: its {what} is a {type(part).__name__}, which no "
        f"spec describes; {_FIX}"
    )


def _options(part, skip=("self", "task")) -> dict:
    """The constructor options of ``part``, read back from its attributes of the same
    names (the experts keep each option under its own name)."""
    options = {}
    for name, param in inspect.signature(type(part).__init__).parameters.items():
        if name in skip or param.kind in (param.VAR_POSITIONAL, param.VAR_KEYWORD):
            continue
        if not hasattr(part, name):
            raise _refuse(f"part (option {name!r} not kept)", part)
        options[name] = getattr(part, name)
    return options


def _policy_spec(policy, folder: Path, what: str) -> tuple[BasePolicySpec, str | None]:
    from vlar_torchrl.policies import DriftingExpert, ScriptedExpert
    from vlar_torchrl.policies.visuomotor import VisuomotorPolicy

    if isinstance(policy, DriftingExpert):
        return BasePolicySpec("drifting-expert", _options(policy)), policy.task
    if isinstance(policy, ScriptedExpert):
        return BasePolicySpec("expert", _options(policy)), policy.task
    if isinstance(policy, VisuomotorPolicy):
        policy.save_pretrained(folder)
        return BasePolicySpec("visuomotor", {"path": str(folder)}), None
    raise _refuse(what, policy)


def _world_model_spec(model, task: str | None, folder: Path):
    from vlar_torchrl.world_models import SimulatorWorldModel, StateEnsembleWorldModel

    if isinstance(model, SimulatorWorldModel):
        env = model.world_model.env
        spec = SimulatorWorldModelSpec(imagine_frames=bool(env.config.render))
        pool = model.world_model.pool_size
        expected = dict(return_sim_state=True, terminate_on_success=True, steps_after_success=0)
        wrong = [k for k, v in expected.items() if getattr(env.config, k) != v]
        if task is not None and getattr(env, "task", task) != task:
            wrong.append(f"task {env.task!r}, not the base policy's {task!r}")
        if wrong or model.chunk_size is not None:
            raise ValueError(
                "cannot save this reasoner whole: its simulator world model's env differs "
                f"from the one a spec's simulator builds ({', '.join(wrong) or 'chunk_size'}); "
                f"{_FIX}"
            )
        return dataclasses.replace(spec, pool_size=pool), getattr(env, "task", task)
    if isinstance(model, StateEnsembleWorldModel):
        model.save_pretrained(folder)
        return StateEnsembleWorldModelSpec(path=str(folder)), task
    raise _refuse("world model", model)


def _value_spec(value, folder: Path):
    from vlar_torchrl.values import OracleRewardValue, PredictedSuccessValue, ProgressValue

    if isinstance(value, OracleRewardValue):
        return OracleValueSpec(reward_scale=value.reward_scale)
    if isinstance(value, ProgressValue):
        value.save_pretrained(folder)
        return ProgressValueSpec(path=str(folder))
    if isinstance(value, PredictedSuccessValue):
        return SuccessValueSpec()
    raise _refuse("value", value)


def _prior_spec(prior, folder: Path) -> PriorSpec | None:
    if prior is None:
        return None
    prior.save_pretrained(folder)
    return PriorSpec(path=str(folder), per_task=prior.tasks is not None)


def spec_of(reasoner, folder: str | Path) -> tuple[ReasonerSpec, str]:
    """The spec and the task of ``reasoner``; its learned parts are saved under
    ``folder`` (a scratch folder: the spec names them there). Raises a ``ValueError``
    naming a part no spec describes."""
    from vlar_torchrl.gaussian_proposal import GaussianProposal
    from vlar_torchrl.prior import KDEPrior
    from vlar_torchrl.search import MCTSPlanner
    from vlar_torchrl.search.horizon import HorizonPlanner

    folder = Path(folder)
    base, task = _policy_spec(reasoner.base_policy, folder / "base", "base policy")
    planner = reasoner.planner
    world_model, task = _world_model_spec(planner.world_model, task, folder / "world_model")
    if task is None:
        raise ValueError(
            "cannot save this reasoner whole: neither its base policy nor its world model "
            f"names the task; {_FIX}"
        )
    value = OracleValueSpec()
    prior = None
    if isinstance(planner, HorizonPlanner):
        value = _value_spec(planner.value, folder / "value")
        rollout = None
        if planner.rollout_policy is not reasoner.base_policy:
            rollout, _ = _policy_spec(planner.rollout_policy, folder / "rollout", "rollout policy")
        planner_spec = HorizonPlannerSpec(horizon=planner.config, rollout_policy=rollout)
    elif isinstance(planner, MCTSPlanner):
        value = _value_spec(planner.value, folder / "value")
        children = planner.prior
        if isinstance(children, GaussianProposal):
            std = children.std.unique()
            if std.numel() != 1:
                raise _refuse("proposal (a std per dimension)", children)
            proposal = GaussianProposalSpec(std=float(std))
        elif isinstance(children, KDEPrior):
            proposal = KDEProposalSpec()
            prior = _prior_spec(children, folder / "prior")
        else:
            raise _refuse("proposal", children)
        planner_spec = PaperPlannerSpec(search=planner.config, proposal=proposal)
    else:  # CEM and MPPI hold their value inside TorchRL's planner env: not read back
        raise _refuse("planner", planner)
    config = reasoner.config
    spec = ReasonerSpec(
        base=base,
        world_model=world_model,
        value=value,
        planner=planner_spec,
        prior=prior,
        alpha=reasoner.alpha,
        search_every=config.search_every,
        chunk_size=config.chunk_size,
    )
    return spec, task
