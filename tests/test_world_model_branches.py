"""bench/world_model_branches.py: a learned world model against the simulator, in the search."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from bench_scripts import load_bench_script
from tensordict import TensorDict

from vlar_torchrl.values import ProgressValue
from vlar_torchrl.world_models import StateEnsembleConfig, StateEnsembleWorldModel


def _bench():
    return load_bench_script("world_model_branches")


def _stats(value, chosen):
    value = torch.tensor(value)
    return TensorDict(
        {
            "child_value": value,
            "chosen": torch.tensor(chosen),
            "fallback": torch.zeros(value.shape[0], dtype=torch.bool),
            "child_correction": torch.zeros(*value.shape, 4),
        },
        batch_size=[value.shape[0]],
    )


def test_counts_of_two_searches_on_hand_built_roots():
    bench = _bench()
    # root 0: the simulator's child 1 reaches success, the model says children 0 and 1 do
    # and keeps the proposal; root 1: neither reaches success, the model corrects anyway
    sim = _stats([[0.2, 1.0, 0.3], [0.1, 0.2, 0.3]], [1, 0])
    wm = _stats([[1.0, 1.0, 0.1], [0.1, 0.2, 1.0]], [0, 2])
    c = bench.compare(sim, wm)
    assert c == {
        "roots": 2,
        "children": 6,
        "real": 1,
        "said": 3,
        "both": 1,
        "sim_fixes": 1,
        "found": 0,
        "same": 0,
        "said_fix": 1,
        "said_0": 1,
        "wm_fixes": 1,
        "false": 1,
    }
    r = bench.row(c | {"hand_1": [0.1], "hand_h": [0.5], "hand_end": [1.0, 3.0], "obj_end": []})
    assert (r["recall"], r["precision"], r["said 0"]) == (1.0, 1 / 3, 1.0)
    assert r["hand end"] in (1.0, 3.0) and r["obj end"] != r["obj end"]  # NaN: none
    # with success_margin 0.05 a predicted success scores 1 - 0.05 (1 - p): 0.97 counts
    margin = _stats([[0.97, 0.97, 0.1], [0.1, 0.2, 0.96]], [0, 2])
    floor = bench.success_floor(SimpleNamespace(success_margin=0.05))
    assert bench.compare(sim, margin, floor) == c
    assert bench.compare(sim, margin)["said"] == 0  # read as if every success scored 1
    other = _stats([[0.2, 1.0, 0.3], [0.1, 0.2, 0.3]], [1, 0])
    other.set("child_correction", torch.ones(2, 3, 4))
    with pytest.raises(RuntimeError, match="different root children"):
        bench.compare(sim, other)


def test_the_simulator_against_itself_agrees_and_a_learned_model_does_not(tmp_path):
    bench = _bench()
    torch.manual_seed(0)
    ProgressValue().save_pretrained(tmp_path / "value")
    untrained = StateEnsembleConfig(hidden=16, success_threshold=0.99)  # no branch ends
    StateEnsembleWorldModel(untrained).save_pretrained(tmp_path / "wm")
    args = {
        "value": str(tmp_path / "value"),
        "horizon": {"horizon": 2, "continuation": 2, "num_children": 3, "value_weight": 0.5},
    }
    sim, learned = bench.specs(args, ["simulator", str(tmp_path / "wm")])
    same, untrained = bench.measure_task(
        "reach", sim, learned, episodes=2, roots=4, roots_per_search=3, max_steps=15, seed=1
    )
    assert same["roots"] == untrained["roots"] == 4 and same["children"] == 12
    assert same["said"] == same["real"] == same["both"]
    # the same search twice: every correction found, those not reaching success "false"
    assert same["found"] == same["wm_fixes"] == same["sim_fixes"] > 0
    assert same["same"] + same["false"] == same["found"]
    assert (
        len(same["hand_end"]) == 12
        and max(same["hand_1"] + same["hand_h"] + same["hand_end"]) == 0.0
    )
    assert len(untrained["hand_end"]) > 0 and max(untrained["hand_end"]) > 0.0
    assert max(untrained["hand_1"]) > 0.0
    with pytest.raises(ValueError, match="value_weight < 1"):
        bench.specs({**args, "horizon": {"value_weight": 1.0}}, ["simulator"])
