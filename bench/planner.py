"""Decision latency of the MCTS planner, and the share of it that is the search's own work.

For B roots in {1, 8, 32}, k children in {4, 8, 16} and depth in {1, 3, 5} (Algorithm 1's
descent, N = 256 candidates per expansion), prints one table per world model:

* ``simulator``: Meta-World physics from exact states (the oracle world model);
* ``mlp``: a state MLP world model of the size a learned one has (random weights: only
  its cost matters here), so the search's bookkeeping is not hidden by physics.

``bookkeeping`` is the share of the decision spent outside world-model and value calls
(prior sampling, Top-k, tree updates, selection), measured in the same run; the
world-model and value columns are the floor those calls alone set. ``tree MB`` is the
memory of the search's preallocated tree (its node states included), the search's own
memory beyond what the models allocate per call. ``peak MB`` is what one whole decision
adds to the process at its peak, the models' calls included (the script runs on the
CPU): the peak resident set (``VmHWM``, reset through ``/proc/self/clear_refs``) over the
resident set before, after ``malloc_trim`` hands freed memory back, so memory the
allocator keeps from an earlier decision is counted again; ``-`` off Linux.

``--mlp-hidden 256,1024,4096`` repeats the MLP table for world models of those widths
(the world model's size); ``--profile`` prints where the time of one decision goes
(cProfile, by function, cumulative) for B = 8, k = 8, depth 3 on each world model.

The prior holds ``--prior-points`` actions (30000: all of a 50-demo mw-dev dataset; a
per-task prior of the same data holds about 3800); its exact density over every stored
point is most of the bookkeeping.

    python bench/planner.py [--repeats 3] [--world-model both|simulator|mlp] [--quick]
                            [--prior-points 30000] [--mlp-hidden 256] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import ctypes
import io
import itertools
import os
import pstats
import statistics
import time

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env, make_env

import vlar_torchrl  # noqa: F401  (headless rendering)
from vlar_torchrl.policies import ScriptedExpert
from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.search import MCTSConfig, MCTSPlanner, Tree
from vlar_torchrl.values import OracleRewardValue
from vlar_torchrl.world_models import SimulatorWorldModel

STATE = ("observation", "state")


class StateMLPDynamics(nn.Module):
    """s' = s + MLP([s, a]); reward and done from the same net (cost stand-in)."""

    def __init__(self, state_dim=39, action_dim=4, hidden=256):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim + action_dim, hidden),
            nn.ELU(),
            nn.Linear(hidden, hidden),
            nn.ELU(),
            nn.Linear(hidden, state_dim + 1),
        )

    def forward(self, state, action):
        out = self.net(torch.cat([state, action], -1))
        done = torch.zeros(*state.shape[:-1], 1, dtype=torch.bool)
        return state + out[..., :-1], out[..., -1:], done


class StateMLPWorld(ModelBasedEnvBase):
    def __init__(self, hidden=256):
        module = TensorDictModule(
            StateMLPDynamics(hidden=hidden),
            in_keys=[STATE, "action"],
            out_keys=[STATE, "reward", "done"],
        )
        super().__init__(module, batch_size=torch.Size([]))
        self.observation_spec = Composite(observation=Composite(state=Unbounded(shape=(39,))))
        self.action_spec = Bounded(-1.0, 1.0, shape=(4,))
        self.reward_spec = Unbounded(shape=(1,))

    def _reset(self, td=None, **kwargs):
        raise NotImplementedError(
            "StateMLPWorld is a cost stand-in: the planner steps it from given root states; "
            "it has no initial state to reset to"
        )


def mlp_value():
    return TensorDictModule(
        nn.Sequential(nn.Linear(39, 256), nn.ELU(), nn.Linear(256, 1), nn.Sigmoid()),
        in_keys=[STATE],
        out_keys=["state_value"],
    )


def roots_for(kind: str, batch: int, task: str):
    env = make_batched_env(task, batch, MetaWorldConfig(render=False, return_sim_state=True))
    td = env.reset(TensorDict({"episode_seed": torch.arange(batch)[:, None]}, [batch]))
    td.set(("reasoner", "proposal"), ScriptedExpert(task)(td.clone())["action"])
    td.set(("reasoner", "rng_key"), torch.arange(batch))
    env.close()
    if kind == "mlp":
        td = td.select(STATE, ("reasoner", "proposal"), ("reasoner", "rng_key"))
    return td


def tree_megabytes(planner: MCTSPlanner, roots: TensorDict) -> float:
    """Bytes of the tree the planner preallocates for ``roots``, in MB."""
    cfg = planner.config
    proposal = roots.get(("reasoner", "proposal")).reshape(roots.shape[0], -1).float()
    tree = Tree.allocate(
        roots.select(*planner.state_keys), proposal, cfg.num_children, cfg.num_expansions
    )
    tensors = [v for v in vars(tree).values() if isinstance(v, torch.Tensor)]
    tensors += list(tree.states.values(True, True))
    return sum(t.numel() * t.element_size() for t in tensors) / 2**20


def _status_kb(field: str) -> int:
    """A ``/proc/self/status`` field in kB (``VmRSS``, ``VmHWM``)."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def decision_peak_megabytes(planner: MCTSPlanner, roots: TensorDict) -> float | None:
    """Memory one decision adds at its peak, in MB (see the module's docstring)."""
    if not os.path.exists("/proc/self/clear_refs"):
        return None
    # no torch API reports the CPU allocator's peak: the kernel's high-water mark of the
    # resident set does, reset by writing 5 to clear_refs (Linux 4.0+)
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
        with open("/proc/self/clear_refs", "w") as refs:
            refs.write("5")
    except OSError:
        return None
    before = _status_kb("VmRSS")
    planner.search(roots)
    return max(_status_kb("VmHWM") - before, 0) / 1024


def profile_decision(planner: MCTSPlanner, roots: TensorDict, title: str) -> None:
    """Where one decision's time goes: cProfile's functions by cumulative time."""
    planner.search(roots)  # warm-up
    profiler = cProfile.Profile()
    profiler.enable()
    planner.search(roots)
    profiler.disable()
    out = io.StringIO()
    stats = pstats.Stats(profiler, stream=out).sort_stats("cumulative")
    stats.print_stats(r"vlar_torchrl|torchrl/envs|prior|phases|simulator|mujoco", 18)
    print(f"\nprofile of one decision: {title}")
    text = out.getvalue()
    print(text[text.index("ncalls") :] if "ncalls" in text else text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--world-model", default="both", choices=["both", "simulator", "mlp"])
    parser.add_argument("--task", default="push")
    parser.add_argument("--prior-points", type=int, default=30000)
    parser.add_argument(
        "--quick", action="store_true", help="B in {1, 8}, k in {4, 8}, depth in {1, 3}"
    )
    parser.add_argument("--mlp-hidden", default="256", help="MLP widths, comma-separated")
    parser.add_argument("--profile", action="store_true", help="profile one decision")
    args = parser.parse_args()
    torch.set_num_threads(1)
    Bs, ks, depths = ([1, 8], [4, 8], [1, 3]) if args.quick else ([1, 8, 32], [4, 8, 16], [1, 3, 5])
    widths = [int(w) for w in args.mlp_hidden.split(",")]
    kinds = ["simulator", "mlp"] if args.world_model == "both" else [args.world_model]
    kinds = [(k, w) for k in kinds for w in (widths if k == "mlp" else [None])]
    g = torch.Generator().manual_seed(0)
    prior = KDEPrior(torch.rand(args.prior_points, 4, generator=g) * 2 - 1)
    torch.manual_seed(0)
    for kind, width in kinds:
        if kind == "simulator":
            world = SimulatorWorldModel(make_env(args.task, render=False, return_sim_state=True))
            value = OracleRewardValue()
        else:
            world, value = StateMLPWorld(width), mlp_value()
        name = kind if width is None else f"{kind} (hidden {width})"
        if args.profile:
            roots = roots_for(kind, 8, args.task)
            planner = MCTSPlanner(world, prior, value, MCTSConfig(num_children=8, max_depth=3))
            profile_decision(planner, roots, f"{name}, B=8, k=8, depth 3")
            continue
        header = (
            f"{'B':>3} {'k':>3} {'depth':>5} {'decision ms':>12} {'model ms':>9} "
            f"{'value ms':>9} {'bookkeeping':>11} {'model steps/s':>13} {'tree MB':>8} "
            f"{'peak MB':>8}"
        )
        print(
            f"\nworld model: {name} (task {args.task}, N=256, descent, prior of "
            f"{args.prior_points} actions, median of {args.repeats})"
        )
        print(header)
        print("-" * len(header))
        for batch in Bs:
            roots = roots_for(kind, batch, args.task)
            for k, depth in itertools.product(ks, depths):
                planner = MCTSPlanner(
                    world, prior, value, MCTSConfig(num_children=k, max_depth=depth)
                )
                planner.search(roots)  # warm-up
                runs = []
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    _, stats = planner.search(roots)
                    wall = time.perf_counter() - t0
                    runs.append(
                        (wall, float(stats["model_time_s"][0]), float(stats["value_time_s"][0]))
                    )
                wall, model, val = (statistics.median(x) for x in zip(*runs))
                share = (wall - model - val) / wall
                steps = batch * k * depth / wall
                memory = tree_megabytes(planner, roots)
                peak = decision_peak_megabytes(planner, roots)
                peak = "-" if peak is None else f"{peak:.2f}"
                print(
                    f"{batch:>3} {k:>3} {depth:>5} {1e3 * wall:>12.2f} {1e3 * model:>9.2f} "
                    f"{1e3 * val:>9.2f} {100 * share:>10.1f}% {steps:>13.0f} {memory:>8.2f} "
                    f"{peak:>8}"
                )


if __name__ == "__main__":
    main()
