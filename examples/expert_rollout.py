"""Roll out Meta-World's scripted expert in a batched TorchRL env and save an image strip.

python examples/expert_rollout.py --task pick-place --out expert_strip.png
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from PIL import Image
from tensordict import TensorDict
from vlar_torchrl.envs import make_batched_env

from vlar_torchrl.evaluation import run_episodes
from vlar_torchrl.policies import ScriptedExpert


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="pick-place")
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--out", default="expert_strip.png")
    args = parser.parse_args()
    torch.set_num_threads(1)

    env = make_batched_env(args.task, args.num_envs, image_size=96)
    episodes = run_episodes(env, ScriptedExpert(args.task), list(range(args.num_envs)), 500)
    for seed, ep in enumerate(episodes):
        print(f"seed {seed}: {ep.shape[0]} steps, success={bool(ep['next', 'success'].any())}")

    # eight frames of the first episode, left to right
    frames = episodes[0]["observation", "image"]
    picks = np.linspace(0, frames.shape[0] - 1, 8).round().astype(int)
    strip = torch.cat([frames[i] for i in picks], dim=-1).permute(1, 2, 0).numpy()
    Image.fromarray(strip).save(args.out)
    print(f"wrote {args.out}")

    # the same first state, restored exactly from a saved sim_state
    single = make_batched_env(args.task, 1, render=False, return_sim_state=True)
    start = single.reset(TensorDict({"episode_seed": torch.tensor([[0]])}, batch_size=[1]))
    again = single.reset(TensorDict({"sim_state": start["sim_state"]}, batch_size=[1]))
    assert torch.equal(start["observation", "state"], again["observation", "state"])
    print("restored the saved state exactly")


if __name__ == "__main__":
    main()
