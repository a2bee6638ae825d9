"""The reasoner on Meta-World with the simulator as world model and the oracle value.

This is the planner's upper-bound configuration (exact dynamics, true task progress): it
measures what the search can do when its models are perfect, before learned world models
and values replace them.

Examples:
    >>> import tempfile, torch
    >>> from vlar_torchrl.envs import make_batched_env, MetaWorldConfig
    >>> from vlar_torchrl.policies.simulated_reasoner import make_simulated_reasoner
    >>> from vlar_torchrl.prior import KDEPrior
    >>> prior_dir = tempfile.mkdtemp() + "/prior"
    >>> KDEPrior(torch.rand(300, 4) * 2 - 1).save_pretrained(prior_dir)
    >>> env = make_batched_env("reach", 2, MetaWorldConfig(render=False, return_sim_state=True))
    >>> policy = make_simulated_reasoner("reach", env, prior=prior_dir,
    ...     search={"num_samples": 32, "num_children": 4, "max_depth": 1})
    >>> env.rollout(2, policy)["action"].shape
    torch.Size([2, 2, 4])
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from vlar_torchrl.envs import make_env
from vlar_torchrl.gaussian_proposal import GaussianProposal
from vlar_torchrl.prior import KDEPrior, KDEPriorConfig
from vlar_torchrl.reasoner import ReasonerConfig, VLAReasoner
from vlar_torchrl.search import MCTSConfig
from vlar_torchrl.search.horizon import HorizonConfig, HorizonPlanner
from vlar_torchrl.search.mpc import MPC_METHODS, MPCConfig, MPCPlanner
from vlar_torchrl.values import LatentProgressValue, OracleRewardValue, ProgressValue
from vlar_torchrl.world_models import ImageWorldModel, SimulatorWorldModel, load_world_model

from .registry import load_policy_factory, reasoner_env_requirements

__all__ = ["load_prior", "make_simulated_reasoner"]


def load_prior(path: str | Path, chunk_size: int = 1, per_task: bool = True) -> KDEPrior:
    """A prior saved by ``vlar fit-prior`` (``save_pretrained``), or fitted on a LeRobot
    dataset folder on the spot (with ``chunk_size`` and ``per_task``)."""
    path = Path(path)
    if (path / "prior.safetensors").exists():
        return KDEPrior.from_pretrained(path)
    if (path / "meta" / "info.json").exists():
        config = KDEPriorConfig(chunk_size=chunk_size, per_task=per_task)
        return KDEPrior.from_lerobot_dataset(path, config)
    raise FileNotFoundError(
        f"{path} is neither a saved prior (prior.safetensors) nor a LeRobot dataset "
        "(meta/info.json); fit one with `vlar fit-prior` or collect one with `vlar collect`"
    )


def make_simulated_reasoner(
    task: str,
    env=None,
    *,
    prior: str | None = None,
    base: str = "drifting-expert",
    base_args: dict | None = None,
    alpha: float = 0.6,
    search_every: int = 1,
    search: dict | None = None,
    per_task_prior: bool = True,
    value: str = "oracle",
    world_model: str = "simulator",
    imagine_frames: bool = False,
    planner: str | None = None,
    horizon: dict | None = None,
    proposal: str | None = None,
    proposal_std: float = 0.1,
    mpc: dict | None = None,
):
    """Policy factory ``reasoner``: ``VLAReasoner(base, prior, simulator, oracle value)``.

    Args:
        task: the Meta-World task.
        env: the evaluation env (it must write ``"sim_state"``).
        prior: a saved prior folder, or a LeRobot dataset folder to fit one from.
        base: the base policy, a registered name or ``module:factory``.
        base_args: keyword arguments of the base policy's factory.
        alpha: injection strength of eq. 1.
        search_every: run the search at every m-th step.
        search: fields of :class:`~vlar_torchrl.search.MCTSConfig` (``num_children``...).
        per_task_prior: when fitting from a dataset, one KDE per instruction.
        value: ``"oracle"`` (the simulator's shaped reward), the folder of a trained
            :class:`~vlar_torchrl.values.ProgressValue` (``vlar train value``, state or
            image), or ``"latent"``: the image world model's own progress head on its
            latent (:class:`~vlar_torchrl.values.LatentProgressValue`, the paper's
            reward head; needs an image world model trained with
            ``--model.progress-head``).
        world_model: ``"simulator"`` (exact Meta-World branches) or the folder of a
            trained :class:`~vlar_torchrl.world_models.StateEnsembleWorldModel`
            (``vlar train world-model``) or
            :class:`~vlar_torchrl.world_models.ImageWorldModel` (``vlar train
            image-world-model``); the oracle value needs the simulator.
        imagine_frames: the simulator world model renders each branch's camera frame
            (at the evaluation env's image size), so the planner records the imagined
            frames of the search and the logs show them (an image world model always
            imagines frames). It costs one render per branch step.
        planner: ``"horizon"`` (the default, unless ``search`` or ``proposal`` options
            are given, which choose ``"paper"``: corrections held for H closed-loop steps of
            the base, leaves continued by the base, ``horizon`` options, see
            :class:`~vlar_torchrl.search.horizon.HorizonConfig`), ``"paper"`` or
            ``"mcts"`` (Algorithm 1 as written, one control step per edge, ``search``
            options; ``"paper"`` is the name of that preset), or TorchRL's
            ``"cem"`` or ``"mppi"`` on the same world model and value (``mpc`` options,
            see :class:`~vlar_torchrl.search.mpc.MPCConfig`; ``prior`` is then unused).
        proposal: the MCTS children: ``"kde"`` (eq. 2's Top-k of the prior) or
            ``"gaussian"`` (the proposal plus ``proposal_std`` Gaussian noise, see
            :class:`~vlar_torchrl.gaussian_proposal.GaussianProposal`). Best-of-N
            re-ranking is ``{"max_depth": 1, "num_children": N}`` with either.
        proposal_std: sigma of the Gaussian proposal.
        horizon: fields of :class:`~vlar_torchrl.search.horizon.HorizonConfig` for
            ``"horizon"`` (``horizon``, ``continuation``, ``num_children``...).
        mpc: fields of :class:`~vlar_torchrl.search.mpc.MPCConfig` for ``"cem"``/``"mppi"``.
    """
    if env is not None and "sim_state" not in env.observation_spec.keys(True, True):
        raise ValueError(
            "the reasoner's simulator world model starts from the env's exact state, but "
            "the env does not write 'sim_state': build it with return_sim_state=True "
            "(vlar eval does this for the reasoner)"
        )
    if planner is None:
        # options of Algorithm 1's tree (search, proposal) choose it; else the default
        planner = "mcts" if (search is not None or proposal is not None) else "horizon"
    if planner == "paper":
        planner = "mcts"
    if planner not in ("horizon", "mcts", *MPC_METHODS):
        raise ValueError(
            f"planner must be 'horizon', 'paper' (or 'mcts'), 'cem' or 'mppi', got {planner!r}"
        )
    proposal = proposal or "kde"
    if proposal not in ("kde", "gaussian"):
        raise ValueError(f"proposal must be 'kde' or 'gaussian', got {proposal!r}")
    try:
        search_config = MCTSConfig(**(search or {}))
        method = planner if planner in MPC_METHODS else "cem"
        mpc_config = MPCConfig(**{"method": method, **(mpc or {})})
        horizon_options = dict(horizon or {})
        for name in ("scales", "correction_dims"):
            if isinstance(horizon_options.get(name), list):
                horizon_options[name] = tuple(horizon_options[name])
        horizon_config = HorizonConfig(**horizon_options)
    except TypeError as err:
        raise ValueError(f"bad search options {json.dumps(search or mpc or horizon)}: {err}")
    horizon_config.validate()
    if planner in MPC_METHODS and mpc_config.method != planner:
        raise ValueError(f"planner={planner!r} but mpc.method={mpc_config.method!r}")
    config = ReasonerConfig(alpha=alpha, search_every=search_every, search=search_config)
    base_policy = load_policy_factory(base)(task, env, **(base_args or {}))

    frame = {}
    image_key = ("observation", "image")
    if imagine_frames and env is not None and image_key in env.observation_spec.keys(True):
        frame["image_size"] = int(env.observation_spec[image_key].shape[-1])

    def world_env():
        return make_env(
            task,
            render=imagine_frames,
            **frame,
            return_sim_state=True,
            terminate_on_success=True,
            steps_after_success=0,
        )

    if value == "latent" and world_model == "simulator":
        raise ValueError(
            'value "latent" is the image world model\'s progress head: pass "world_model": '
            "the folder of an image world model trained with --model.progress-head"
        )
    if world_model == "simulator":
        # a pool of one env per episode being searched (each stays on its episode's scene)
        batch = 1 if env is None else max(1, env.batch_size.numel())
        model = SimulatorWorldModel(world_env, pool_size=batch)
    else:
        if value == "oracle":
            raise ValueError(
                "the oracle value reads the simulator's reward, which a learned world model "
                'does not predict; pass a trained value ("value": FOLDER)'
            )
        model = load_world_model(world_model)  # a state or an image world model
    if value == "oracle":
        scorer = OracleRewardValue(reward_scale=10.0)
    elif value == "latent":
        if not isinstance(model, ImageWorldModel):
            raise ValueError(
                f'value "latent" reads an image world model\'s latent, but {world_model} holds '
                f"a {type(model).__name__}; train one with `vlar train image-world-model "
                "--model.progress-head`"
            )
        scorer = LatentProgressValue(model).eval()
    else:
        scorer = ProgressValue.from_pretrained(value).eval()
    if planner in MPC_METHODS:
        search_planner = MPCPlanner(model, scorer, mpc_config)
        return VLAReasoner(base_policy, config=config, planner=search_planner)
    if planner == "horizon":
        # a prior is loaded (and so checked) when given; only "kde" corrections draw on it
        kde = None if prior is None else load_prior(prior, per_task=per_task_prior)
        if horizon_config.source == "kde" and kde is None:
            raise ValueError(
                'the horizon search\'s "kde" corrections need "prior": a saved prior or a '
                "LeRobot dataset folder"
            )
        search_planner = HorizonPlanner(model, base_policy, scorer, horizon_config, prior=kde)
        return VLAReasoner(base_policy, config=config, planner=search_planner)
    if proposal == "gaussian":
        dim = math.prod(model.action_spec.shape)
        space = model.action_spec.space
        children = GaussianProposal(dim, proposal_std, space.low.flatten(), space.high.flatten())
    else:
        if prior is None:
            raise ValueError(
                'the KDE proposal needs "prior": a saved prior or a LeRobot dataset folder '
                '(or choose "proposal": "gaussian", or "planner": "cem"/"mppi")'
            )
        children = load_prior(prior, per_task=per_task_prior)
    return VLAReasoner(base_policy, children, model, scorer, config)


make_simulated_reasoner.env_requirements = reasoner_env_requirements
