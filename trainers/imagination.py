"""The pipeline's stages for the horizon search's imagination around a base that sees
the camera (the visuomotor BC, LeRobot's ACT).

Neither world model renders the images such a base reads, so inside them a state policy
distilled from the base's own rollouts acts in its place (``train-rollout-policy``). The
search's look-ahead then runs that rollout policy for ``R`` steps in the learned world
model, and the model's success head says whether a correction reaches success. The
states the rollout policy visits are not the demonstrations' nor quite the base's:
``collect-rollout-policy-episodes`` collects the rollout policy's own episodes in the
simulator (it reads the state alone, so the env does not render and the episodes are
cheap), with the search's own held corrections added on a share of its periods
(:class:`~vlar_torchrl.policies.held_correction.HeldCorrection`: the branches the search
imagines, played in the simulator), and the world model trains on them as well.
On the main table's development layouts (BENCHMARKS.md section 5, "Around BC") the world
model that also saw 200 episodes of the rollout policy fixed 7 and broke 1 of 40 layouts
with predicted success, against 4 / 1 without.

Example:
    >>> from vlar_torchrl.trainers.imagination import rollout_policy_options
    >>> rollout_policy_options("runs/main/rollout-policy")
    {'rollout_policy': 'visuomotor', 'rollout_policy_args': {'path': 'runs/main/rollout-policy'}}
"""

from __future__ import annotations

from pathlib import Path

from vlar_torchrl.components.base_policy import BasePolicySpec
from vlar_torchrl.components.policy_args import ReasonerPolicyArgs
from vlar_torchrl.policies.visuomotor import VisuomotorConfig
from vlar_torchrl.pretrained import check_weight_files

from .collect import collect
from .policy import TrainPolicyConfig, train_policy
from .stage_inputs import check_stage_inputs, parts_of

__all__ = [
    "ROLLOUT_POLICY_SEED_OFFSET",
    "collect_rollout_policy_episodes",
    "correction_options",
    "reads_frames",
    "rollout_policy_options",
    "SIMULATOR_CONTINUATIONS",
    "simulator_options",
    "train_rollout_policy",
]

#: the rollout policy's episodes are on layouts ``seed + 32000`` on: unseen in the
#: demonstrations (``seed`` on), the base's rollouts (``seed + 30000`` on) and the
#: evaluations (``seed + 20000`` on, 50 per task in the main table)
ROLLOUT_POLICY_SEED_OFFSET = 32_000


def reads_frames(policy: str, base_args: dict) -> bool:
    """Whether the base policy sees the camera (its factory asks the env to render)."""
    return bool(BasePolicySpec(policy=policy, args=base_args).env_requirements().get("render"))


def rollout_policy_options(folder) -> dict:
    """The reasoner options that run the rollout policy saved in ``folder``."""
    return {"rollout_policy": "visuomotor", "rollout_policy_args": {"path": str(folder)}}


#: who continues the simulator world model's branches after a held correction
SIMULATOR_CONTINUATIONS = ("rollout-policy", "base")


def simulator_options(continuation: str, rollout_args: dict) -> dict:
    """The reasoner options of the columns searching in the simulator, whose branches
    the horizon search continues (``R`` steps after each held correction) with:

    * ``"rollout-policy"``: the distilled state rollout policy (``rollout_args``, as in
      the learned world model), cheap: the branches render nothing;
    * ``"base"``: the base itself, on the camera frame the simulator renders for every
      branch step (``imagine_frames``). The look-ahead then follows the policy that will
      act after the correction, not a stand-in for it; on development layouts it kept
      more of BC's successes on push-wall (BENCHMARKS.md section 6, "The base itself in
      the simulator's look-ahead"), at about 4 times the decision cost (one render per
      branch step).

    Where no rollout policy is needed (``rollout_args`` empty: a base that reads the
    state, or Algorithm 1) the base continues the branches already and nothing is added.

    Example:
        >>> simulator_options("base", rollout_policy_options("runs/main/rollout-policy"))
        {'imagine_frames': True}
        >>> simulator_options("base", {})
        {}
    """
    if continuation not in SIMULATOR_CONTINUATIONS:
        raise ValueError(
            f"unknown simulator continuation {continuation!r}: choose one of "
            f"{', '.join(SIMULATOR_CONTINUATIONS)}"
        )
    if continuation == "base" and rollout_args:
        return {"imagine_frames": True}
    return dict(rollout_args)


def train_rollout_policy(
    cfg, base_args: dict, rollouts: Path, folder: Path, reasoner_args: dict, progress
) -> dict:
    """Train (or keep) the state rollout policy of a base that sees the camera under the
    horizon search; returns the reasoner options that use it (``{}`` when none is
    needed). ``cfg`` is the :class:`~vlar_torchrl.trainers.pipeline.PipelineConfig`."""
    planner = ReasonerPolicyArgs.from_dict(dict(reasoner_args)).planner_name()
    frames = reads_frames(cfg.base_policy, base_args)
    if not frames or planner != "horizon":
        why = planner if frames else "the base reads no images"
        print(f"[train-rollout-policy] not needed ({why})")
        return {}
    if (folder / "model.safetensors").exists():
        print(f"[train-rollout-policy] {folder} exists, skipping")
        return rollout_policy_options(folder)
    try:
        info = train_policy(
            TrainPolicyConfig(
                data=(rollouts,),
                out=folder,
                steps=cfg.rollout_policy_steps,
                seed=cfg.seed,
                policy=VisuomotorConfig(use_image=False, chunk_size=1),
            ),
            progress=progress,
        )
    except ValueError as err:  # too few rollouts to hold any out
        raise ValueError(
            f"[train-rollout-policy] {err} (the base's rollouts in {rollouts}): raise "
            "rollouts_per_task, or run the paper preset (reasoner_args "
            '\'{"planner": "paper"}\')'
        ) from err
    print(
        f"[train-rollout-policy] held-out error against the base's own actions "
        f"{info['val_action_mse']:.4f} (their mean {info['val_action_mse_mean_baseline']:.4f})"
        f" -> {folder}"
    )
    return rollout_policy_options(folder)


def correction_options(reasoner_args: dict, rate: float) -> dict:
    """The :class:`~vlar_torchrl.policies.held_correction.HeldCorrection` options that
    mimic the horizon search of ``reasoner_args``: its first scale, held ``horizon``
    steps of every ``horizon + continuation``, in its corrected dims, at ``rate``."""
    _, horizon, _ = ReasonerPolicyArgs.from_dict(dict(reasoner_args)).options()
    return {
        "scale": float(horizon.scales[0]),
        "hold": int(horizon.horizon),
        "period": int(horizon.horizon + horizon.continuation),
        "rate": float(rate),
        "dims": list(horizon.correction_dims),
    }


def collect_rollout_policy_episodes(
    cfg, rollout_args: dict, reasoner_args: dict, out: Path, progress
) -> Path | None:
    """Collect (or keep) ``cfg.rollout_policy_episodes_per_task`` episodes per task of the
    rollout policy in ``rollout_args`` into ``out``, on an env that does not render, with
    the search's held corrections on a ``cfg.rollout_policy_correction_rate`` share of
    its periods; the dataset's folder, or ``None`` when there is no rollout policy or
    none are asked for."""
    if not rollout_args or cfg.rollout_policy_episodes_per_task == 0:
        why = "no rollout policy" if not rollout_args else "rollout_policy_episodes_per_task 0"
        print(f"[collect-rollout-policy-episodes] not needed ({why})")
        return None
    policy, policy_args = rollout_args["rollout_policy"], rollout_args["rollout_policy_args"]
    if cfg.rollout_policy_correction_rate > 0:
        options = correction_options(reasoner_args, cfg.rollout_policy_correction_rate)
        policy_args = {"policy": policy, "policy_args": policy_args, **options}
        policy = "held-correction"
    # a folder collected with another rollout policy or correction rate is refused
    stage = "collect-rollout-policy-episodes"
    asked = {"policy": policy, "policy_args": policy_args}
    check_weight_files(*parts_of(asked).values())  # damage is not a retrained part
    check_stage_inputs(out.parent, stage, out, asked)
    if (out / "meta" / "info.json").exists():
        print(f"[{stage}] {out} exists, skipping")
        return out
    info = collect(
        cfg.episodes_config(
            policy,
            policy_args,
            cfg.rollout_policy_episodes_per_task,
            out,
            cfg.seed + ROLLOUT_POLICY_SEED_OFFSET,
            cfg.env_config(render=False),
        ),
        progress=progress,
    )
    print(
        f"[collect-rollout-policy-episodes] {info['episodes']} episodes of the rollout policy "
        f"({info['success_rate']:.0%} successful), {info['frames']} frames -> {out}"
    )
    return out
