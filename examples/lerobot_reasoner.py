"""The default reasoner around a LeRobot policy, with learned parts only: no simulator.

The base is a LeRobot ACT policy (``vlar train lerobot``). The default horizon search,
gated for a learned value (docs/reasoner.md, "The gate for a learned value"), imagines in
the learned state world model (``vlar train world-model``) and scores what it imagines
with the learned progress value (``vlar train value``). That world model renders no
camera frames, so inside it a state policy acts in ACT's place: one distilled from ACT's
own rollouts (``vlar collect --policy lerobot --keep all``, then ``vlar train policy
--policy.no-use-image --policy.chunk-size 1``; docs/reasoner.md). The env is only the real
world here: the search never steps it. It compares ACT alone and the reasoner on the same
layouts.

python examples/lerobot_reasoner.py --act runs/act \
    --world-model runs/main/world-model-retrained --value runs/main/value \
    --rollout-policy runs/main/rollout-policy --task reach
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env

from vlar_torchrl.components import ReasonerSpec


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--act", required=True, help="the folder of `vlar train lerobot`")
    parser.add_argument("--world-model", required=True, help="`vlar train world-model`")
    parser.add_argument("--value", required=True, help="`vlar train value`")
    parser.add_argument("--rollout-policy", required=True, help="a state policy")
    parser.add_argument("--task", default="reach")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--max-steps", type=int, default=150)
    args = parser.parse_args()
    torch.set_num_threads(1)

    spec = ReasonerSpec.from_dict({
        "base": {"policy": "lerobot", "args": {"path": args.act}},
        "world_model": {"type": "state-ensemble", "path": args.world_model},
        "value": {"type": "progress", "path": args.value},
        "planner": {
            "type": "horizon",  # gated for the learned value by default
            "rollout_policy": {"policy": "visuomotor", "args": {"path": args.rollout_policy}},
        },
    })  # fmt: skip
    print(f"the env provides only {spec.env_requirements()}")  # no simulator state
    cfg = MetaWorldConfig(max_steps=args.max_steps, **spec.env_requirements())
    layouts = TensorDict({"episode_seed": torch.arange(args.episodes)[:, None]}, [args.episodes])
    for name in ("ACT alone", "reasoner"):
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
        success = td["next", "success"].any(1).reshape(-1).tolist()
        print(f"{name:>9}: success {success} after {td.shape[1]} steps")
        if name == "reasoner":
            searched = td["reasoner", "searched"]
            chosen = td["reasoner", "search", "chosen"][searched]
            corrected, kept = int((chosen > 0).sum()), int((chosen == 0).sum())
            print(
                f"           {int(searched.sum())} searches, a correction chosen in "
                f"{corrected}, the base's own branch kept in {kept}"
            )
        env.close()


if __name__ == "__main__":
    main()
