"""Wrap a weak base policy with the default reasoner and compare both on the same layouts.

The base is the drifting expert (Meta-World's expert with a consistent error in where it
believes the hand is: something to fix). The reasoner is the default horizon search,
imagining in the exact simulator and scored by the oracle value (exact, so not gated as a
learned value is), dropped in where the base was in a plain ``env.rollout``
(docs/reasoner.md lists every option).

python examples/reasoner_rollout.py --task push --episodes 4
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env

from vlar_torchrl.components import ReasonerSpec


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="push")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--max-steps", type=int, default=500, help="steps per episode")
    args = parser.parse_args()
    torch.set_num_threads(1)

    spec = ReasonerSpec.from_dict({
        "base": {"policy": "drifting-expert"},
        "planner": {"type": "horizon"},
    })  # fmt: skip
    cfg = MetaWorldConfig(render=False, max_steps=args.max_steps, **spec.env_requirements())
    layouts = TensorDict(
        {"episode_seed": torch.arange(args.episodes)[:, None] + 20_000}, [args.episodes]
    )
    for name in ("base", "reasoner"):
        env = make_batched_env(args.task, args.episodes, cfg)
        policy = (
            spec.build(args.task, env) if name == "reasoner" else spec.base.build(args.task, env)
        )
        td = env.rollout(
            args.max_steps,
            policy,
            tensordict=env.reset(layouts.clone()),
            auto_reset=False,
            break_when_any_done=False,
            break_when_all_done=True,
        )
        success = td["next", "success"].any(1).float().mean().item()
        print(f"{name:>8}: success {100 * success:.0f}% over {args.episodes} layouts")
        if name == "reasoner":
            searched = td["reasoner", "searched"]
            stats = td["reasoner", "search"][searched]
            print(
                f"          {int(searched.sum())} searches, "
                f"{stats['time_s'].mean().item() * 1e3:.0f} ms per search, "
                f"a correction chosen in {int((stats['chosen'] > 0).sum())}"
            )
        env.close()


if __name__ == "__main__":
    main()
