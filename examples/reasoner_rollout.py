"""Wrap a weak base policy with VLA-Reasoner and compare both on the same layouts.

Builds every part by hand, as a TorchRL user would: a KDE prior fitted on a LeRobot
dataset, the simulator world model (a ``ModelBasedEnvBase``), the oracle value, and the
reasoner dropped in where the base policy was, in a plain ``env.rollout``.

python examples/reasoner_rollout.py --dataset data/mw-dev --task push --episodes 4
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env, make_env

from vlar_torchrl.policies import DriftingExpert
from vlar_torchrl.prior import KDEPrior, KDEPriorConfig
from vlar_torchrl.reasoner import ReasonerConfig, VLAReasoner
from vlar_torchrl.search import MCTSConfig
from vlar_torchrl.values import OracleRewardValue
from vlar_torchrl.world_models import SimulatorWorldModel


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--dataset", required=True, help="a LeRobot dataset (vlar collect)")
    parser.add_argument("--task", default="push")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--alpha", type=float, default=0.6)
    args = parser.parse_args()
    torch.set_num_threads(1)

    prior = KDEPrior.from_lerobot_dataset(args.dataset, KDEPriorConfig(per_task=True))
    world_model = SimulatorWorldModel(
        lambda: make_env(args.task, render=False, return_sim_state=True),
        pool_size=args.episodes,
    )
    base = DriftingExpert(args.task)
    reasoner = VLAReasoner(
        base,
        prior,
        world_model,
        OracleRewardValue(),
        ReasonerConfig(alpha=args.alpha, search=MCTSConfig(q_normalization="minmax")),
    )
    seeds = TensorDict(
        {"episode_seed": torch.arange(args.episodes)[:, None] + 20_000}, [args.episodes]
    )
    for name, policy in (("base", base), ("reasoner", reasoner)):
        env = make_batched_env(
            args.task, args.episodes, MetaWorldConfig(render=False, return_sim_state=True)
        )
        td = env.rollout(
            500,
            policy,
            tensordict=env.reset(seeds.clone()),
            auto_reset=False,
            break_when_any_done=False,
            break_when_all_done=True,
        )
        success = td["next", "success"].any(1).float().mean().item()
        print(f"{name:>8}: success {100 * success:.0f}% over {args.episodes} layouts")
        if name == "reasoner":
            stats = td["reasoner", "search"]
            print(
                f"          {stats['time_s'].mean().item() * 1e3:.0f} ms per decision, "
                f"{stats['expansions'].float().mean().item():.1f} expansions"
            )


if __name__ == "__main__":
    main()
