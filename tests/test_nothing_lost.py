"""Nothing lost, nothing silently wrong (issue 46): saving never deletes what it did not
write, a saved reasoner holds every folder it loads, a spec that disagrees with its
reasoner is refused, set-up errors stop a run before its first episode, and the faults
of the command line end in one line with exit status 2."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, instruction_for, make_batched_env

from vlar_torchrl.policies.visuomotor import VisuomotorConfig, VisuomotorPolicy
from vlar_torchrl.prior import KDEPrior
from vlar_torchrl.reasoner_io import SpecReasoner, save_reasoner
from vlar_torchrl.values import ProgressValue, ProgressValueConfig
from vlar_torchrl.world_models import StateEnsembleConfig, StateEnsembleWorldModel

TINY_HORIZON = {"horizon": 2, "continuation": 2, "num_children": 3, "num_expansions": 1}


def _parts(root, tasks=("reach",)):
    """Saved components with untrained weights (what matters is that they come back)."""
    torch.manual_seed(0)
    instructions = [instruction_for(t) for t in tasks]
    config = StateEnsembleConfig(members=2, hidden=16, tasks=instructions)
    StateEnsembleWorldModel(config).save_pretrained(root / "wm")
    ProgressValue(ProgressValueConfig(input="state", hidden=16)).save_pretrained(root / "v")
    KDEPrior(torch.rand(300, 4) * 2 - 1).save_pretrained(root / "prior")
    rollout = VisuomotorConfig(instructions=instructions, use_image=False, hidden=16, chunk_size=1)
    VisuomotorPolicy(rollout).save_pretrained(root / "rollout")
    return root


def _horizon_spec(parts, **horizon):
    return {
        "base": {"policy": "drifting-expert", "args": {"seed": 3}},
        "world_model": {"type": "state-ensemble", "path": str(parts / "wm")},
        "value": {"type": "progress", "path": str(parts / "v")},
        "prior": {"path": str(parts / "prior")},
        "planner": {
            "type": "horizon",
            "horizon": {**TINY_HORIZON, **horizon},
            "rollout_policy": {"policy": "visuomotor", "args": {"path": str(parts / "rollout")}},
        },
    }


def _actions(reasoner, seed=4, steps=4):
    env = make_batched_env("reach", 1, MetaWorldConfig(render=False, max_steps=20))
    td = env.reset(TensorDict({"episode_seed": torch.tensor([[seed]])}, [1]))
    return env.rollout(steps, reasoner, tensordict=td, auto_reset=False)["action"]


# ------------------------------------------------------------------ 1. data loss
def test_saving_over_its_own_reasoner_keeps_the_users_files(tmp_path):
    parts = _parts(tmp_path / "parts")
    reasoner = SpecReasoner.from_spec(_horizon_spec(parts), "reach")
    folder = tmp_path / "saved"
    reasoner.save_pretrained(folder)
    (folder / "NOTES.md").write_text("my notes")
    (folder / "eval-run").mkdir()
    (folder / "eval-run" / "results.json").write_text("{}")
    (folder / "world_model" / "stale.txt").write_text("inside a saved part")
    reasoner.save_pretrained(folder)  # over its own save
    assert (folder / "NOTES.md").read_text() == "my notes"
    assert (folder / "eval-run" / "results.json").read_text() == "{}"
    assert not (folder / "world_model" / "stale.txt").exists()  # its own part, replaced
    meta = json.loads((folder / "config.json").read_text())
    assert meta["files"] == ["config.json", "prior", "rollout_policy", "value", "world_model"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left
    SpecReasoner.from_pretrained(folder)


@pytest.mark.parametrize("what", ["other-files", "component", "file"])
def test_a_folder_that_is_not_its_own_is_refused_and_left_alone(tmp_path, what):
    parts = _parts(tmp_path / "parts")
    reasoner = SpecReasoner.from_spec(_horizon_spec(parts), "reach")
    folder = tmp_path / "target"
    if what == "other-files":
        folder.mkdir()
        (folder / "NOTES.md").write_text("mine")
    elif what == "component":  # a saved world model is not a saved reasoner
        shutil.copytree(parts / "wm", folder)
    else:
        folder.write_text("a file")
    before = sorted(p.name for p in folder.iterdir()) if folder.is_dir() else None
    with pytest.raises(FileExistsError, match="choose another folder"):
        reasoner.save_pretrained(folder)
    if before is not None:
        assert sorted(p.name for p in folder.iterdir()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["parts", "target"]


def test_a_component_is_not_saved_over_another_saved_folder(tmp_path):
    parts = _parts(tmp_path / "parts")
    reasoner_folder = tmp_path / "saved"
    SpecReasoner.from_spec(_horizon_spec(parts), "reach").save_pretrained(reasoner_folder)
    before = (reasoner_folder / "config.json").read_text()
    value = ProgressValue(ProgressValueConfig(input="state", hidden=16))
    with pytest.raises(FileExistsError, match="format 'vlar_torchrl.VLAReasoner'.*another folder"):
        value.save_pretrained(reasoner_folder)
    assert (reasoner_folder / "config.json").read_text() == before
    with pytest.raises(FileExistsError, match="StateEnsembleWorldModel"):
        value.save_pretrained(parts / "wm")
    value.save_pretrained(parts / "v")  # over its own kind: replaced
    ProgressValue.from_pretrained(parts / "v")


# ------------------------------------------------------------------ 2. self-contained
def test_a_saved_reasoner_holds_every_folder_it_loads(tmp_path):
    parts = _parts(tmp_path / "parts")
    spec = _horizon_spec(parts)
    spec["base"] = {"policy": "visuomotor", "args": {"path": str(parts / "rollout")}}
    reasoner = SpecReasoner.from_spec(spec, "reach")
    expected = [_actions(reasoner, seed) for seed in (4, 5)]
    folder = tmp_path / "saved"
    reasoner.save_pretrained(folder)
    text = (folder / "config.json").read_text()
    assert str(tmp_path) not in text  # no path of the originals
    moved = tmp_path / "moved-away"
    parts.rename(moved)  # every original gone from where the spec named it
    again = SpecReasoner.from_pretrained(folder)
    for seed, want in zip((4, 5), expected):
        assert torch.equal(_actions(again, seed), want)
    # the rollout policy is the saved copy: changing the original changes nothing
    moved.rename(parts)
    VisuomotorPolicy(
        VisuomotorConfig(
            instructions=[instruction_for("reach")], use_image=False, hidden=16, chunk_size=1
        )
    ).save_pretrained(parts / "rollout")
    assert torch.equal(_actions(SpecReasoner.from_pretrained(folder), 4), expected[0])


# ------------------------------------------------------------------ 3. the spec is checked
def test_a_spec_that_disagrees_with_the_reasoner_is_refused_naming_the_fields(tmp_path):
    parts = _parts(tmp_path / "parts")
    reasoner = SpecReasoner.from_spec(_horizon_spec(parts), "reach")
    folder = tmp_path / "saved"
    with pytest.raises(ValueError) as err:
        save_reasoner(reasoner, folder, spec={}, task="reach")
    text = str(err.value)
    for field in (
        "planner.horizon.horizon",
        "planner.horizon.continuation",
        "planner.horizon.num_children",
    ):
        assert field in text
    assert "(spec 8, reasoner 2)" in text
    assert not folder.exists()
    save_reasoner(reasoner, folder, spec=_horizon_spec(parts), task="reach")  # the same: saved
    assert SpecReasoner.from_pretrained(folder).spec.planner.horizon.horizon == 2
    paper = {"planner": {"type": "paper", "search": {"max_depth": 1}}}
    with pytest.raises(ValueError, match=r"planner.type \(spec 'paper', reasoner HorizonPlanner"):
        save_reasoner(reasoner, tmp_path / "other", spec=paper, task="reach")
