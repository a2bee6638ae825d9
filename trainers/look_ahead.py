"""Who acts in the horizon search's look-ahead around a base that sees the camera.

Neither world model renders the images such a base reads (the visuomotor BC, LeRobot's
ACT), so inside them a state policy distilled from the base's own rollouts acts in its
place (the pipeline's ``train-rollout-policy``), and the world model also trains on
that policy's own episodes (``collect-rollout-policy-episodes``): on the main table's
development layouts the world model that also saw 200 of them fixed 7 and broke 1 of 40
layouts, against 4 / 1 without (BENCHMARKS.md). In the simulator the base itself can
continue the branches instead, on frames rendered for each branch step.

Example:
    >>> from vlar_torchrl.trainers.look_ahead import rollout_policy_options
    >>> rollout_policy_options("runs/main/rollout-policy")
    {'rollout_policy': 'visuomotor', 'rollout_policy_args': {'path': 'runs/main/rollout-policy'}}
"""

from __future__ import annotations

from vlar_torchrl.components.base_policy import BasePolicySpec

__all__ = ["SIMULATOR_CONTINUATIONS", "reads_frames", "rollout_policy_options", "simulator_options"]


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
