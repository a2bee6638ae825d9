"""What limits the reasoner on learned parts: how each part ranks the children of a node.

From states the base policy visits, the prior expands k children around the base action
(eq. 2), exactly as the planner's first expansion does. Each child is then scored three
ways, side by side on the same children:

* ``sim+oracle``: the simulator's next state, scored by the oracle (true shaped reward);
* ``sim+value``: the simulator's next state, scored by the learned value;
* ``wm+value``: the learned world model's predicted next state, scored by the learned value.

Printed per task: the mean over roots of Spearman's correlation between the children's
rankings (learned value vs oracle on true states; world model vs simulator under the same
value), the spread of the learned value over the children (std; a search can only choose
between children the value tells apart), and the world model's one-step error on the
children against copying the state.

    python bench/child_ranking.py --policy runs/main/policy --prior runs/main/prior \\
        --value runs/main/value --world-model runs/main/world-model
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from tensordict import NonTensorStack, TensorDict  # noqa: E402
from torchrl.data import NonTensor  # noqa: E402
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env, make_env, resolve_tasks  # noqa

from vlar_torchrl.policies import load_policy_factory  # noqa: E402
from vlar_torchrl.policies.simulated_reasoner import load_prior  # noqa: E402
from vlar_torchrl.values import OracleRewardValue, ProgressValue  # noqa: E402
from vlar_torchrl.world_models import SimulatorWorldModel, StateEnsembleWorldModel  # noqa: E402

STATE = ("observation", "state")


def _rank_corr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Spearman's correlation along the last dim (rows with no spread give NaN)."""

    def ranks(x):
        return x.argsort(-1).argsort(-1).double()

    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(-1, keepdim=True), rb - rb.mean(-1, keepdim=True)
    return (ra * rb).sum(-1) / ((ra * ra).sum(-1) * (rb * rb).sum(-1)).sqrt()


def _visited_states(task, policy_path, episodes, roots, seed):
    env = make_batched_env(
        task, episodes, MetaWorldConfig(render=True, return_sim_state=True, max_steps=200)
    )
    policy = load_policy_factory("visuomotor")(task, env, path=policy_path)
    # the seeds alone: a reset tensordict that also holds sim_state restores that state
    seeds = torch.arange(seed, seed + episodes).reshape(-1, 1)
    start = env.reset(TensorDict({"episode_seed": seeds}, batch_size=[episodes]))
    with torch.no_grad():
        traj = env.rollout(200, policy, tensordict=start, break_when_any_done=False)
    env.close()
    flat = traj.reshape(-1)
    alive = ~flat.get("done").reshape(-1)
    index = alive.nonzero().reshape(-1)
    g = torch.Generator().manual_seed(seed)
    pick = index[torch.randperm(index.numel(), generator=g)[:roots]]
    return flat[pick], policy


def measure(task, args) -> dict:
    roots_td, policy = _visited_states(task, args.policy, args.episodes, args.roots, args.seed)
    prior = load_prior(args.prior)
    value = ProgressValue.from_pretrained(args.value).eval()
    oracle = OracleRewardValue(reward_scale=10.0)
    learned = StateEnsembleWorldModel.from_pretrained(args.world_model)
    sim = SimulatorWorldModel(
        lambda: make_env(
            task,
            render=False,
            return_sim_state=True,
            terminate_on_success=True,
            steps_after_success=0,
        ),
        pool_size=1,
    )
    r, k = roots_td.shape[0], args.children
    with torch.no_grad():
        proposal = policy(roots_td.clone())["action"]
        instruction = roots_td.get("language_instruction")
        task_ids = prior.task_index(instruction)
        children, _ = prior.expand(
            proposal,
            args.samples,
            k,
            task=None if task_ids is None else torch.as_tensor(task_ids),
            generator=torch.Generator().manual_seed(args.seed),
            include_anchor=True,
        )
        spec = sim.full_observation_spec
        keys = [
            key
            for key in spec.keys(True, True)
            if not isinstance(spec[key], NonTensor) and key in roots_td.keys(True, True)
        ]
        sim_in = roots_td.select(*keys).unsqueeze(1).expand(r, k).clone()
        sim_in.set("action", children)
        sim_next = sim.step(sim_in).get("next")
        v_oracle = oracle(sim_next.clone())["state_value"].reshape(r, k)
        v_sim = value(sim_next.clone())["state_value"].reshape(r, k)
        wm_in = roots_td.select(STATE).unsqueeze(1).expand(r, k).clone()
        wm_in.set("action", children)
        if learned.config.tasks is not None:  # a task-conditioned model reads the instruction
            names = instruction.tolist() if hasattr(instruction, "tolist") else [instruction] * r
            wm_in["language_instruction"] = NonTensorStack.from_list([[n] * k for n in names])
        wm_next = learned.step(wm_in).get("next")
        v_wm = value(wm_next.clone())["state_value"].reshape(r, k)
        true_state, pred_state = sim_next.get(STATE), wm_next.get(STATE)
        copy = roots_td.get(STATE).unsqueeze(1).expand_as(true_state)

    def nanmean(x):
        ok = torch.isfinite(x)
        return float(x[ok].mean()) if ok.any() else float("nan")

    return {
        "value vs oracle": nanmean(_rank_corr(v_sim, v_oracle)),
        "wm vs sim": nanmean(_rank_corr(v_wm, v_sim)),
        "value spread": float(v_sim.std(-1).mean()),
        "oracle spread": float(v_oracle.std(-1).mean()),
        "wm mse": float(((pred_state - true_state) ** 2).mean()),
        "copy mse": float(((copy - true_state) ** 2).mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True)
    parser.add_argument("--prior", required=True)
    parser.add_argument("--value", required=True)
    parser.add_argument("--world-model", required=True)
    parser.add_argument("--suite", default="mw-dev")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--roots", type=int, default=48)
    parser.add_argument("--samples", type=int, default=256)
    parser.add_argument("--children", type=int, default=8)
    parser.add_argument("--seed", type=int, default=40_000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = {task: measure(task, args) for task in resolve_tasks(args.suite)}
    cols = list(next(iter(rows.values())))
    print(f"{'task':24} " + " ".join(f"{c:>15}" for c in cols))
    for task, row in rows.items():
        print(f"{task:24} " + " ".join(f"{row[c]:15.3g}" for c in cols))
    mean = {c: sum(r[c] for r in rows.values()) / len(rows) for c in cols}
    print(f"{'mean':24} " + " ".join(f"{mean[c]:15.3g}" for c in cols))


if __name__ == "__main__":
    main()
