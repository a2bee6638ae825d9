"""The reasoner inside a TorchRL ``Collector``: batches of frames, as for training or logging.

A reasoner is a TensorDict module, so a ``torchrl.collectors.Collector`` takes it as its
policy like any other. Here the default spec: the horizon search around the drifting
expert, imagining in the exact simulator, scored by the oracle value (docs/reasoner.md).
Each batch holds the reasoner's own keys beside the env's: ``("reasoner", "searched")``
marks the steps where it searched, ``("reasoner", "search")`` holds each search's stats.

python examples/reasoner_collector.py --task reach --frames-per-batch 64 --total-frames 128
"""

from __future__ import annotations

import argparse

import torch
from torchrl.collectors import Collector
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env

from vlar_torchrl.components import ReasonerSpec


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="reach")
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--frames-per-batch", type=int, default=64)
    parser.add_argument("--total-frames", type=int, default=128)
    parser.add_argument("--max-steps", type=int, default=500, help="steps per episode")
    args = parser.parse_args()
    torch.set_num_threads(1)

    spec = ReasonerSpec()  # the defaults: drifting expert, simulator, oracle value, horizon
    cfg = MetaWorldConfig(render=False, max_steps=args.max_steps, **spec.env_requirements())
    env = make_batched_env(args.task, args.num_envs, cfg)
    env.set_seed(0)  # each env draws its episodes' layouts from this
    reasoner = spec.build(args.task, env)

    collector = Collector(
        env,
        reasoner,
        frames_per_batch=args.frames_per_batch,
        total_frames=args.total_frames,
        auto_register_policy_transforms=True,  # the InitTracker marking episode starts
    )
    frames = 0
    try:
        for i, batch in enumerate(collector):
            frames += batch.numel()
            searched = batch["reasoner", "searched"]
            stats = batch["reasoner", "search"][searched]
            print(
                f"batch {i}: {batch.numel()} frames of {tuple(batch.batch_size)}, "
                f"{int(searched.sum())} searches, "
                f"{1e3 * stats['time_s'].mean().item():.0f} ms each, "
                f"{int(batch['next', 'success'].sum())} frames at success, "
                f"{int(batch['next', 'done'].sum())} episodes ended"
            )
    finally:
        collector.shutdown()
    print(f"collected {frames} frames")


if __name__ == "__main__":
    main()
