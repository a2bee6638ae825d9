"""How far off is a learned state world model where the search uses it?

Starts the model at every state of the base policy's own recorded rollouts (a LeRobot
dataset collected with ``vlar collect --policy BASE --keep all``; failures are where a
search has something to correct), feeds it the actions really taken, and prints per
episode outcome (failed, succeeded) and per ``k`` in (1, H, H + R) of the horizon search's
defaults: the open-loop MSE of the state, the MSE of copying the start state, their
ratio (below 1: the model is worth having), the ensemble's mean disagreement and the
Spearman correlation of disagreement with error over the starts (its calibration), and
whether the model's success head says what really happened: the share of starts whose
episode reached success within k steps (``reach``), the share the model said did
(``said``), its recall and precision.
See :func:`vlar_torchrl.world_models.kstep.kstep_errors`.

    python bench/world_model_kstep.py --world-model runs/main/world_model \\
        --rollouts data/drift-rollouts --max-starts 4000 [--dims positions]

``--dims`` compares only some state dims: ``positions`` drops the object quaternions of
Meta-World's observation (dims 7-10 and 14-17, and 25-28 and 32-35 of the previous frame:
on failures, where objects are knocked over, they dominate the error), or give
``START:STOP`` ranges, comma-separated.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from tensordict import NonTensorStack, TensorDict  # noqa: E402

from vlar_torchrl.data import read_columns  # noqa: E402
from vlar_torchrl.search.horizon import HorizonConfig  # noqa: E402
from vlar_torchrl.world_models import StateEnsembleWorldModel  # noqa: E402
from vlar_torchrl.world_models.kstep import STATE, kstep_errors  # noqa: E402
from vlar_torchrl.world_models.state_ensemble import INSTRUCTION  # noqa: E402


def padded_episodes(cols: dict, success: torch.Tensor | None = None):
    """``[N, T]`` trajectories of states, actions and each episode's instruction (under
    ``"language_instruction"``, which a task-conditioned model reads) from the rows of
    ``read_columns``, their lengths, and each episode's outcome (any ``next.success``)."""
    episodes = torch.unique(cols["episode_index"])
    rows = [torch.nonzero(cols["episode_index"] == e).flatten() for e in episodes]
    lengths = torch.tensor([len(r) for r in rows])
    t = int(lengths.max())
    state_dim, action_dim = cols["observation.state"].shape[1], cols["action"].shape[1]
    states, actions = torch.zeros(len(rows), t, state_dim), torch.zeros(len(rows), t, action_dim)
    outcome = torch.zeros(len(rows), dtype=torch.bool)
    reached = torch.zeros(len(rows), t, dtype=torch.bool)
    data = {STATE: states, "action": actions}
    for i, r in enumerate(rows):
        states[i, : len(r)] = cols["observation.state"][r]
        actions[i, : len(r)] = cols["action"][r]
        if success is not None:
            outcome[i] = bool(success[r].any())
            reached[i, : len(r)] = success[r]
    if success is not None:
        data["success"] = reached  # after each step's action, for the success agreement
    trajectories = TensorDict(data, [len(rows), t])
    names = [cols["tasks"][int(cols["task_index"][r[0]])] for r in rows]
    trajectories[INSTRUCTION] = NonTensorStack.from_list([[name] * t for name in names])
    return trajectories, lengths, outcome


#: Meta-World's 39-dim observation without its four object quaternions (see the docstring)
POSITIONS = "0:7,11:14,18:25,29:32,36:39"


def parse_dims(text: str | None) -> list[int] | None:
    """``"0:3,5:7"`` (or ``"positions"``) -> ``[0, 1, 2, 5, 6]``; ``None`` -> ``None``."""
    if text is None:
        return None
    text = POSITIONS if text == "positions" else text
    dims = []
    for part in text.split(","):
        start, _, stop = part.partition(":")
        if not start.strip().isdigit() or not stop.strip().isdigit() or int(stop) <= int(start):
            raise SystemExit(f"--dims: {part!r} is not a START:STOP range (e.g. 0:7)")
        dims.extend(range(int(start), int(stop)))
    return dims


def _success_columns(success: dict | None) -> str:
    """Real and predicted success within k, the model's recall and precision."""
    if success is None:
        return ""
    cells = [success[key] for key in ("real", "predicted", "recall", "precision")]
    return "".join(" " + ("-" if x is None else format(x, ">6.2f")) for x in cells)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--world-model", required=True, help="a vlar train world-model folder")
    parser.add_argument("--rollouts", required=True, nargs="+", help="LeRobot dataset folders")
    parser.add_argument("--ks", default=None, help="comma-separated k (default: 1, H, H + R)")
    parser.add_argument("--max-starts", type=int, default=4000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dims", default=None, help='"positions" or START:STOP,... ranges')
    parser.add_argument("--out", default=None, help="write the rows as JSON here")
    parser.add_argument(
        "--by-task", action="store_true", help="one group per task and outcome (not per outcome)"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    defaults = HorizonConfig()
    ks = (
        [int(k) for k in args.ks.split(",")]
        if args.ks
        else [1, defaults.horizon, defaults.horizon + defaults.continuation]
    )
    dims = parse_dims(args.dims)
    model = StateEnsembleWorldModel.from_pretrained(args.world_model)
    cols = read_columns(args.rollouts, ["observation.state", "action", "next.success"])
    trajectories, lengths, outcome = padded_episodes(cols, cols["next.success"].flatten() > 0)
    # a task-conditioned model reads each episode's instruction at reset
    reset_keys = [STATE] + ([INSTRUCTION] if model.config.tasks is not None else [])
    groups = [("failed", ~outcome), ("succeeded", outcome)]
    if args.by_task:
        names = trajectories[:, 0].get(INSTRUCTION).tolist()
        groups = [
            (f"{task[:24]} {label}", torch.tensor([n == task for n in names]) & pick)
            for task in dict.fromkeys(names)
            for label, pick in groups
        ]
    width = max(9, *(len(name) for name, _ in groups))
    print(
        f"{len(lengths)} episodes ({int(outcome.sum())} succeeded), {int(lengths.sum())} steps; "
        f"k = {ks}; at most {args.max_starts} starts per group"
    )
    header = f"{'episodes':>{width}} {'k':>4} {'starts':>7} {'mse':>10} {'copy mse':>10}"
    header += f" {'ratio':>7}"
    print(
        header + f" {'spread':>8} {'calib':>6} {'reach':>6} {'said':>6} {'recall':>6} {'prec':>6}"
    )
    table = []
    for name, pick in groups:
        if not bool(pick.any()):
            continue
        rows = kstep_errors(
            model,
            trajectories[pick],
            ks,
            lengths=lengths[pick],
            max_starts=args.max_starts,
            dims=dims,
            seed=args.seed,
            progress=True,
            reset_keys=reset_keys,
        )
        for k, row in rows.items():
            table.append({"episodes": name, "k": k, **row})
            fmt = lambda x, f: "-" if x is None else format(x, f)  # noqa: E731
            print(
                f"{name:>{width}} {k:>4} {row['starts']:>7} {row['mse']:>10.3g} "
                f"{row['copy_last_mse']:>10.3g} {fmt(row['ratio'], '>7.3f')} "
                f"{fmt(row['spread'], '>8.3g')} {fmt(row['calibration'], '>6.2f')}"
                + _success_columns(row["success"])
            )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(table, f, indent=2)


if __name__ == "__main__":
    main()
