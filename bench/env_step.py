"""Milliseconds per Meta-World environment step, with and without a camera image.

Prints, side by side in one run: the raw Meta-World step, our TorchRL env without an image,
with a 64 px image, and a default (unoptimised) Meta-World frame for comparison.

    python bench/env_step.py [--steps 500] [--task push]
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
import torch
from vlar_torchrl.envs import make_env

import vlar_torchrl  # noqa: F401  (headless rendering)


def per_step_ms(fn, steps: int) -> float:
    fn()  # warm-up (GL context, caches)
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    return 1000 * (time.perf_counter() - t0) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--task", default="push")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    actions = torch.as_tensor(rng.uniform(-1, 1, (args.steps + 1, 4)), dtype=torch.float32)

    def torchrl_env(**kw):
        env = make_env(args.task, max_steps=500, terminate_on_success=False, **kw)
        state = {"td": env.reset(), "i": 0}

        def step():
            td = state["td"]
            if int(td["step_count"]) >= 499:
                td = env.reset()
            td["action"] = actions[state["i"] % len(actions)]
            state["td"] = env.step(td)["next"]
            state["i"] += 1

        return step

    raw = make_env(args.task, render=False).sim
    raw.reset()
    counter = {"n": 0}

    def raw_step():
        if raw.curr_path_length >= 499:
            raw.reset()
        raw.step(actions[counter["n"] % len(actions)].numpy())
        counter["n"] += 1

    default_model = make_env(args.task, render=False).sim
    default_renderer = mujoco.Renderer(default_model.model, 64, 64)  # shadows, multisampling on

    def default_frame():
        default_renderer.update_scene(default_model.data, camera="corner4")
        default_renderer.render()

    rows = [
        ("Meta-World step (raw, no TorchRL)", per_step_ms(raw_step, args.steps)),
        ("env.step, no image", per_step_ms(torchrl_env(render=False), args.steps)),
        ("env.step, 64 px image", per_step_ms(torchrl_env(image_size=64), args.steps)),
        ("env.step, 128 px image", per_step_ms(torchrl_env(image_size=128), args.steps)),
        ("one default Meta-World 64 px frame", per_step_ms(default_frame, 100)),
    ]
    base = rows[1][1]
    print(f"task {args.task}, {args.steps} steps, torch threads 1")
    print(f"{'what':38s} {'ms/step':>8s} {'x no-image':>11s}")
    for name, ms in rows:
        print(f"{name:38s} {ms:8.2f} {ms / base:11.2f}")


if __name__ == "__main__":
    main()
