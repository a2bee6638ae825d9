"""Decision latency of the planners, and the share of it that is the search's own work.

Two planners, each from B roots at once, on two world models:

* ``horizon``: the default planner (:class:`~vlar_torchrl.search.horizon.HorizonPlanner`):
  for B in {1, 8, 32}, its default ``HorizonConfig`` (H = 8, R = 16, k = 8, 1 expansion)
  and other sizes: k = 4; k = 16 with 4 expansions; H + R = 4 + 12 (the last two not for
  the simulator at B = 32);
* ``paper``: the paper preset (:class:`~vlar_torchrl.search.MCTSPlanner`, Algorithm 1's
  descent, N = 256 candidates per expansion): B in {1, 8, 32}, k in {4, 8, 16}, depth in
  {1, 3, 5}.

World models:

* ``simulator``: Meta-World physics from exact states (the oracle world model); the
  horizon search's rollout policy is the drifting expert (``--rollout drifting``, the
  default base policy) or the scripted expert (``--rollout scripted``);
* ``mlp``: a state MLP world model of the size a learned one has (random weights: only
  its cost matters here), so the search's bookkeeping is not hidden by physics. It
  predicts the state vector only, so the horizon search's rollout policy is a small MLP
  state policy (39 -> 256 -> 4, random weights) standing in for a distilled base policy.

The **floor** is the time spent inside the models' calls: the world model's ``step`` and
the value, and for the horizon search also the rollout policy, which is called once per
imagined step (continuing the leaves by the base policy is part of the method, so its
calls count as model calls). The three parts are printed separately (``model ms``,
``value ms``, ``policy ms``); ``ratio`` is decision time over floor and ``bookkeeping``
the share of the decision outside the floor (prior sampling, Top-k, corrections, tree
updates, selection, TensorDict handling). ``tree MB`` (paper preset) is the memory of the
search's preallocated tree (its node states included). ``peak MB`` is what one whole
decision adds at its peak, the models' calls included: on the CPU the peak resident set
(``VmHWM``, reset through ``/proc/self/clear_refs``) over the resident set before, after
``malloc_trim`` hands freed memory back, so memory the allocator keeps from an earlier
decision is counted again (``-`` off Linux); on CUDA ``torch.cuda.max_memory_allocated``
over the memory allocated before.

The prior holds ``--prior-points`` actions (30000: all of a 50-demo mw-dev dataset; a
per-task prior of the same data holds about 3800). ``--density-points`` sets the prior's
``KDEPriorConfig.density_points`` (default: the config's; ``none``: the exact density over
every stored point); ``--check-density`` runs the equality test of that setting against
the exact density (below) instead of the tables.

``--mlp-hidden 256,1024,4096`` repeats the MLP tables for world models of those widths;
``--profile`` prints where the time of one decision goes (cProfile, by function) for
B = 8 with each planner's default size on each world model; ``--device cuda`` runs the
models and planners on the GPU (the simulator's physics stays on the CPU).

    python bench/planner.py [--planner both|horizon|paper] [--world-model both|simulator|mlp]
                            [--repeats 3] [--quick] [--prior-points 30000]
                            [--density-points N|none] [--mlp-hidden 256] [--profile]
                            [--device cpu|cuda] [--rollout drifting|scripted]
                            [--check-density [--check-keys 8]]

**Equality test of the expansions' density** (``--check-density``). For the bench's prior
and a prior of the scripted expert's actions on mw-dev (noisy, 40 episodes per task:
about 25000 actions, a quarter of them clipped at the bounds), it compares the paper
preset with the density of ``--density-points`` against the exact density: 256 seeded
decisions on the MLP stand-in (B = 32 roots, ``--check-keys`` 8 rng keys), and the log
prior of 2048 seeded Top-k children. It passes when the chosen root child is the same in
at least 99% of the decisions and the children's log prior is within 0.02 nats at the
99th percentile and 0.1 nats at most. It also reports the log-prior part for a prior of
chunks of 4 of the same actions (16 dims), which ``density_max_dim`` keeps exact by
default.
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
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env, make_env

import vlar_torchrl  # noqa: F401  (headless rendering)
from vlar_torchrl.policies import DriftingExpert, ScriptedExpert
from vlar_torchrl.prior import KDEPrior, KDEPriorConfig
from vlar_torchrl.search import MCTSConfig, MCTSPlanner, Tree
from vlar_torchrl.search.horizon import HorizonConfig, HorizonPlanner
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
        done = torch.zeros(*state.shape[:-1], 1, dtype=torch.bool, device=state.device)
        return state + out[..., :-1], out[..., -1:], done


class StateMLPWorld(ModelBasedEnvBase):
    def __init__(self, hidden=256, device="cpu"):
        module = TensorDictModule(
            StateMLPDynamics(hidden=hidden),
            in_keys=[STATE, "action"],
            out_keys=[STATE, "reward", "done"],
        ).to(device)
        super().__init__(module, device=device, batch_size=torch.Size([]))
        self.observation_spec = Composite(
            observation=Composite(state=Unbounded(shape=(39,), device=device)), device=device
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(4,), device=device)
        self.reward_spec = Unbounded(shape=(1,), device=device)

    def _reset(self, td=None, **kwargs):
        raise NotImplementedError(
            "StateMLPWorld is a cost stand-in: the planner steps it from given root states; "
            "it has no initial state to reset to"
        )


def mlp_value(device="cpu"):
    return TensorDictModule(
        nn.Sequential(nn.Linear(39, 256), nn.ELU(), nn.Linear(256, 1), nn.Sigmoid()),
        in_keys=[STATE],
        out_keys=["state_value"],
    ).to(device)


def mlp_policy(device="cpu"):
    """A state policy of the MLP world model's state (a distilled base policy's size)."""
    return TensorDictModule(
        nn.Sequential(nn.Linear(39, 256), nn.ELU(), nn.Linear(256, 4), nn.Tanh()),
        in_keys=[STATE],
        out_keys=["action"],
    ).to(device)


class TimedPolicy(TensorDictModuleBase):
    """Runs ``policy`` and adds the seconds of each call to ``seconds``."""

    def __init__(self, policy: TensorDictModuleBase, device: torch.device):
        super().__init__()
        self.policy = policy
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)
        self.seconds = 0.0
        self._cuda = device.type == "cuda"

    def forward(self, tensordict):
        if self._cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        out = self.policy(tensordict)
        if self._cuda:
            torch.cuda.synchronize()
        self.seconds += time.perf_counter() - start
        return out


def simulator_factory(task: str):
    """The simulator world model's env, as the reasoner builds it (a success ends a branch)."""

    def make():
        return make_env(
            task,
            render=False,
            return_sim_state=True,
            terminate_on_success=True,
            steps_after_success=0,
        )

    return make


def roots_for(kind: str, batch: int, task: str, proposer=None, device="cpu"):
    """B roots: reset states of B layouts, with the proposal (``proposer``'s action, the
    scripted expert's by default) and one rng key per root."""
    env = make_batched_env(task, batch, MetaWorldConfig(render=False, return_sim_state=True))
    td = env.reset(TensorDict({"episode_seed": torch.arange(batch)[:, None]}, [batch]))
    proposer = proposer if proposer is not None else ScriptedExpert(task)
    td.set(("reasoner", "proposal"), proposer(td.clone())["action"])
    td.set(("reasoner", "rng_key"), torch.arange(batch))
    env.close()
    if kind == "mlp":
        td = td.select(STATE, ("reasoner", "proposal"), ("reasoner", "rng_key"))
    return td.to(device)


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


def decision_peak_megabytes(planner, roots: TensorDict, device: torch.device) -> float | None:
    """Memory one decision adds at its peak, in MB (see the module's docstring)."""
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
        planner.search(roots)
        torch.cuda.synchronize()
        return max(torch.cuda.max_memory_allocated(device) - before, 0) / 2**20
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


def profile_decision(planner, roots: TensorDict, title: str) -> None:
    """Where one decision's time goes: cProfile's functions, cumulative and own time."""
    planner.search(roots)  # warm-up
    profiler = cProfile.Profile()
    profiler.enable()
    planner.search(roots)
    profiler.disable()
    print(f"\nprofile of one decision: {title}")
    for order, pattern, count in (
        ("cumulative", r"vlar_torchrl|torchrl/envs|tensordict|prior|phases|simulator", 22),
        ("tottime", "", 14),
    ):
        out = io.StringIO()
        stats = pstats.Stats(profiler, stream=out).sort_stats(order)
        stats.print_stats(*([pattern] if pattern else []), count)
        text = out.getvalue()
        print(f"by {order}:")
        print(text[text.index("ncalls") :] if "ncalls" in text else text)


def timed_decisions(planner, roots, repeats: int, policy: TimedPolicy | None, device):
    """Median wall, world-model, value and policy seconds of ``repeats`` decisions, and the
    last decision's statistics."""
    planner.search(roots)  # warm-up (and the prior's region index, when it has one)
    runs = []
    for _ in range(repeats):
        if policy is not None:
            policy.seconds = 0.0
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        _, stats = planner.search(roots)
        if device.type == "cuda":
            torch.cuda.synchronize()
        wall = time.perf_counter() - t0
        model, value = float(stats["model_time_s"][0]), float(stats["value_time_s"][0])
        runs.append((wall, model, value, 0.0 if policy is None else policy.seconds))
    return (*(statistics.median(x) for x in zip(*runs)), stats)


def _row(cells: list[tuple[str, int]]) -> str:
    return " ".join(f"{text:>{width}}" for text, width in cells)


def paper_table(name, world, value, prior, args, device, batches, ks, depths) -> None:
    header = _row(PAPER_COLUMNS)
    density = prior.density_points
    print(
        f"\npaper preset (MCTSPlanner), world model: {name} (task {args.task}, N=256, "
        f"descent, prior of {args.prior_points} actions, density over "
        f"{'all' if density is None else density} points, median of {args.repeats})"
    )
    print(header)
    print("-" * len(header))
    for batch in batches:
        roots = roots_for(args.kind, batch, args.task, device=device)
        for k, depth in itertools.product(ks, depths):
            planner = MCTSPlanner(
                world, value, MCTSConfig(num_children=k, max_depth=depth), prior=prior
            )
            wall, model, val, _, _ = timed_decisions(planner, roots, args.repeats, None, device)
            floor = model + val
            peak = decision_peak_megabytes(planner, roots, device)
            print(
                _row(
                    [
                        (f"{batch}", 3),
                        (f"{k}", 3),
                        (f"{depth}", 5),
                        (f"{1e3 * wall:.2f}", 12),
                        (f"{1e3 * model:.2f}", 9),
                        (f"{1e3 * val:.2f}", 9),
                        (f"{1e3 * floor:.2f}", 9),
                        (f"{wall / floor:.2f}", 6),
                        (f"{100 * (wall - floor) / wall:.1f}%", 11),
                        (f"{batch * k * depth / wall:.0f}", 13),
                        (f"{tree_megabytes(planner, roots):.2f}", 8),
                        ("-" if peak is None else f"{peak:.2f}", 8),
                    ]
                )
            )


PAPER_COLUMNS = [
    ("B", 3),
    ("k", 3),
    ("depth", 5),
    ("decision ms", 12),
    ("model ms", 9),
    ("value ms", 9),
    ("floor ms", 9),
    ("ratio", 6),
    ("bookkeeping", 11),
    ("model steps/s", 13),
    ("tree MB", 8),
    ("peak MB", 8),
]
HORIZON_COLUMNS = [
    ("B", 3),
    ("k", 3),
    ("exp", 3),
    ("H+R", 5),
    ("decision ms", 12),
    ("model ms", 9),
    ("value ms", 9),
    ("policy ms", 9),
    ("floor ms", 9),
    ("ratio", 6),
    ("bookkeeping", 11),
    ("model steps/s", 13),
    ("peak MB", 8),
]


def horizon_sizes(quick: bool) -> list[HorizonConfig]:
    """The default HorizonConfig first, then a few sizes around it."""
    sizes = [HorizonConfig(), HorizonConfig(num_children=4)]
    # the default until 2026-12-17: two expansions to depth 2, R = 24
    sizes.append(HorizonConfig(num_expansions=2, max_depth=2, continuation=24))
    if not quick:
        sizes += [
            HorizonConfig(num_children=16, num_expansions=4),
            HorizonConfig(horizon=4, continuation=12),
        ]
    return sizes


def horizon_table(name, world, value, policy, args, device, batches) -> None:
    header = _row(HORIZON_COLUMNS)
    print(
        f"\nhorizon search (HorizonPlanner), world model: {name} (task {args.task}, rollout "
        f"policy: {policy.policy.__class__.__name__ if args.kind == 'simulator' else 'MLP'}"
        f", median of {args.repeats}; floor = world model + value + rollout policy)"
    )
    print(header)
    print("-" * len(header))
    for batch in batches:
        proposer = policy if args.kind == "simulator" else None
        roots = roots_for(args.kind, batch, args.task, proposer=proposer, device=device)
        # the simulator at B = 32 runs the two smaller sizes only (the others take minutes)
        for config in horizon_sizes(args.quick or (args.kind == "simulator" and batch > 8)):
            planner = HorizonPlanner(world, value, config, rollout_policy=policy).to(device)
            timed = timed_decisions(planner, roots, args.repeats, policy, device)
            wall, model, val, pol, stats = timed
            floor = model + val + pol
            steps = int(stats["world_model_steps"].sum())
            peak = decision_peak_megabytes(planner, roots, device)
            print(
                _row(
                    [
                        (f"{batch}", 3),
                        (f"{config.num_children}", 3),
                        (f"{config.num_expansions}", 3),
                        (f"{config.horizon}+{config.continuation}", 5),
                        (f"{1e3 * wall:.2f}", 12),
                        (f"{1e3 * model:.2f}", 9),
                        (f"{1e3 * val:.2f}", 9),
                        (f"{1e3 * pol:.2f}", 9),
                        (f"{1e3 * floor:.2f}", 9),
                        (f"{wall / floor:.2f}", 6),
                        (f"{100 * (wall - floor) / wall:.1f}%", 11),
                        (f"{steps / wall:.0f}", 13),
                        ("-" if peak is None else f"{peak:.2f}", 8),
                    ]
                )
            )


# ------------------------------------------------------------------ equality test
def expert_episodes(episodes: int) -> list[torch.Tensor]:
    """The scripted expert's actions (noise 0.1) on ``episodes`` layouts of each mw-dev
    task, one ``[T, 4]`` tensor per episode."""
    from vlar_torchrl.envs.tasks import resolve_tasks

    actions = []
    for task in resolve_tasks("mw-dev"):
        env = make_env(task, render=False, terminate_on_success=True, steps_after_success=5)
        for seed in range(episodes):
            td = env.reset(TensorDict({"episode_seed": torch.tensor([1000 + seed])}, []))
            policy = ScriptedExpert(task, noise_std=0.1)
            actions.append(env.rollout(200, policy, tensordict=td, auto_reset=False)["action"])
        env.close()
    return actions


def check_density(points: torch.Tensor, name: str, args, chunk_size: int = 1) -> bool:
    """The equality test of the module's docstring for one prior; prints and returns it.

    A prior of chunks (``chunk_size > 1``) gets the log-prior part only (the MLP stand-in
    steps single actions), with ``density_max_dim`` raised so that the setting applies.
    """
    density = args.density_points
    dim = points.shape[-1]
    exact = KDEPrior(points, KDEPriorConfig(chunk_size=chunk_size, density_points=None))
    config = KDEPriorConfig(chunk_size=chunk_size, density_points=density, density_max_dim=dim)
    fast = KDEPrior(points, config)
    g = torch.Generator().manual_seed(2026)
    anchors = exact.sample(256, generator=g)
    noise = (torch.rand(256, 256, generator=g), torch.randn(256, 256, dim, generator=g))
    t0 = time.perf_counter()
    children, fast_lp = fast.expand(anchors, 256, 8, noise=noise)
    build = time.perf_counter() - t0
    same_children, exact_lp = exact.expand(anchors, 256, 8, noise=noise)
    assert torch.equal(children, same_children)
    err = (fast_lp - exact_lp).abs().flatten()
    p99, worst = float(err.quantile(0.99)), float(err.max())
    passed = p99 <= 0.02 and worst <= 0.1
    decisions = ""
    if chunk_size == 1:
        torch.manual_seed(0)
        world, value = StateMLPWorld(args.mlp_widths[0]), mlp_value()
        roots = roots_for("mlp", 32, args.task)
        same = total = 0
        dq = 0.0
        for key in range(args.check_keys):
            roots.set(("reasoner", "rng_key"), torch.arange(32) + 1000 * (key + 1))
            a = MCTSPlanner(world, value, MCTSConfig(), prior=exact).search(roots.clone())[1]
            b = MCTSPlanner(world, value, MCTSConfig(), prior=fast).search(roots.clone())[1]
            same += int((a["chosen"] == b["chosen"]).sum())
            total += 32
            dq = max(dq, float((a["child_q"] - b["child_q"]).abs().max()))
        passed = passed and same >= 0.99 * total
        decisions = (
            f"; chosen root child equal in {same}/{total} decisions, max |child Q change| {dq:.2e}"
        )
    print(
        f"{name} ({points.shape[0]} points of {dim} dims), density over {density} points "
        f"(first call {build:.2f} s, the region index included): log prior |error| over "
        f"{err.numel()} Top-k children: median {float(err.median()):.5f}, p99 {p99:.5f}, max "
        f"{worst:.5f} nats{decisions}: {'PASS' if passed else 'FAIL'}"
    )
    return passed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--planner", default="both", choices=["both", "horizon", "paper"])
    parser.add_argument("--world-model", default="both", choices=["both", "simulator", "mlp"])
    parser.add_argument("--task", default="push")
    parser.add_argument("--prior-points", type=int, default=30000)
    parser.add_argument(
        "--density-points",
        default=None,
        help="KDEPriorConfig.density_points of the prior ('none': exact; default: the config's)",
    )
    parser.add_argument(
        "--quick", action="store_true", help="B in {1, 8}; fewer sizes of each planner"
    )
    parser.add_argument("--mlp-hidden", default="256", help="MLP widths, comma-separated")
    parser.add_argument("--profile", action="store_true", help="profile one decision")
    parser.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    parser.add_argument("--rollout", default="drifting", choices=["drifting", "scripted"])
    parser.add_argument("--check-density", action="store_true", help="the equality test")
    parser.add_argument("--check-keys", type=int, default=8)
    parser.add_argument("--check-episodes", type=int, default=40)
    args = parser.parse_args()
    torch.set_num_threads(1)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available")
    args.mlp_widths = [int(w) for w in args.mlp_hidden.split(",")]
    if args.density_points is None:
        args.density_points = KDEPriorConfig().density_points
    elif str(args.density_points).lower() == "none":
        args.density_points = None
    else:
        args.density_points = int(args.density_points)
    g = torch.Generator().manual_seed(0)
    points = torch.rand(args.prior_points, 4, generator=g) * 2 - 1
    if args.check_density:
        print(f"equality test of density_points={args.density_points} against the exact density")
        ok = check_density(points, "bench prior (uniform)", args)
        episodes = expert_episodes(args.check_episodes)
        ok &= check_density(torch.cat(episodes), "mw-dev expert prior", args)
        print(f"4-d action priors: {'PASS' if ok else 'FAIL'}")
        windows = torch.cat([e.unfold(0, 4, 1).transpose(1, 2).flatten(1) for e in episodes])
        check_density(windows, "mw-dev expert chunks of 4", args, chunk_size=4)
        return
    if args.quick:
        batches, ks, depths = [1, 8], [4, 8], [1, 3]
    else:
        batches, ks, depths = [1, 8, 32], [4, 8, 16], [1, 3, 5]
    prior = KDEPrior(points, KDEPriorConfig(density_points=args.density_points), device=device)
    kinds = ["simulator", "mlp"] if args.world_model == "both" else [args.world_model]
    kinds = [(k, w) for k in kinds for w in (args.mlp_widths if k == "mlp" else [None])]
    planners = ["horizon", "paper"] if args.planner == "both" else [args.planner]
    torch.manual_seed(0)
    for kind, width in kinds:
        args.kind = kind
        if kind == "simulator":
            value = OracleRewardValue()
            base = DriftingExpert(args.task) if args.rollout == "drifting" else None
            base = base or ScriptedExpert(args.task)
            policy = TimedPolicy(base, device)
        else:
            world = StateMLPWorld(width, device=device)
            value = mlp_value(device)
            policy = TimedPolicy(mlp_policy(device), device)
        name = kind if width is None else f"{kind} (hidden {width})"
        for which in planners:
            if kind == "simulator":
                # the paper preset's table steps one env (as before); the horizon search
                # gets a pool of one env per root, as the reasoner builds it
                if which == "paper":
                    env = make_env(args.task, render=False, return_sim_state=True)
                    world = SimulatorWorldModel(env, device=device)
                else:
                    world = SimulatorWorldModel(
                        simulator_factory(args.task), pool_size=32, device=device
                    )
            if args.profile:
                roots = roots_for(kind, 8, args.task, device=device)
                if which == "paper":
                    planner = MCTSPlanner(world, value, MCTSConfig(), prior=prior)
                    profile_decision(planner, roots, f"paper preset, {name}, B=8, k=8, depth 3")
                else:
                    planner = HorizonPlanner(
                        world, value, HorizonConfig(), rollout_policy=policy
                    ).to(device)
                    title = f"horizon search, {name}, B=8, default HorizonConfig"
                    profile_decision(planner, roots, title)
                continue
            if which == "paper":
                paper_table(name, world, value, prior, args, device, batches, ks, depths)
            else:
                horizon_table(name, world, value, policy, args, device, batches)


if __name__ == "__main__":
    main()
