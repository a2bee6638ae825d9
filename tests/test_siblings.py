"""The search's own siblings (issue 16): recorded through imagine()'s trace, collected to
a resumable folder, and ranked by the value's pairwise loss."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from vlar_torchrl.envs import make_env
from vlar_torchrl.trainers.siblings import (
    CollectSiblingsConfig,
    SiblingRecorder,
    collect_siblings,
    load_siblings,
)
from vlar_torchrl.trainers.value import leaf_scores, sibling_rank_loss

from vlar_torchrl.policies import ScriptedExpert
from vlar_torchrl.search.horizon import HorizonConfig
from vlar_torchrl.search.imagine import imagine
from vlar_torchrl.values import OracleRewardValue
from vlar_torchrl.world_models import SimulatorWorldModel


def test_the_trace_records_every_row_at_every_step_it_took():
    env = make_env("reach", render=False, return_sim_state=True)
    model = SimulatorWorldModel(
        make_env(
            "reach",
            render=False,
            return_sim_state=True,
            terminate_on_success=True,
            steps_after_success=0,
        )
    )
    # a fixed layout: with a drawn one, whether some rows end early would vary
    layout = TensorDict({"episode_seed": torch.tensor([7])}, batch_size=[])
    start = env.reset(layout).unsqueeze(0).expand(4).clone()
    correction = torch.tensor([[0.0] * 4, [0.5, 0, 0, 0], [-0.5, 0, 0, 0], [0, 0.5, 0, 0]])
    steps, record_at = 50, 5
    recorder = SiblingRecorder()
    recorder.start(4, steps, 39)
    out = imagine(
        model,
        ScriptedExpert("reach"),
        OracleRewardValue(),
        start,
        steps,
        correction=correction,
        correction_steps=30,
        record_at=record_at,
        trace=recorder,
    )
    assert out.done.any() and not out.done.all()  # some rows end early: the mapping matters
    taken = torch.isfinite(recorder.labels).sum(1)
    assert torch.equal(taken, out.steps)
    assert torch.equal(torch.isfinite(recorder.states).all(-1).sum(1), out.steps)
    assert torch.equal(leaf_scores(recorder.labels, recorder.labels), out.score)
    recorded = out.recorded.get(("observation", "state")).float()
    assert torch.equal(recorder.states[:, record_at - 1], recorded)
    with pytest.raises(RuntimeError, match="start"):
        SiblingRecorder()(0, torch.arange(1), None)


def _small(out, **kw) -> CollectSiblingsConfig:
    horizon = HorizonConfig(horizon=2, continuation=2, num_children=3)
    base = dict(suite="reach", episodes_per_task=2, roots_per_task=3, roots_per_search=2)
    return CollectSiblingsConfig(**{**base, "max_steps": 15, "horizon": horizon, "out": out, **kw})


def test_collect_siblings_writes_the_search_children_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "sib"
    info = collect_siblings(_small(out), progress=False)
    data = load_siblings(out)
    assert info["roots"] == 3 and data["states"].shape == (3, 3, 4, 39)
    assert data["labels"].shape == (3, 3, 4) and torch.isfinite(data["labels"]).all()
    assert ((data["labels"] >= 0) & (data["labels"] <= 1)).all()
    assert torch.equal(data["correction"][:, 0], torch.zeros(3, 4))  # child 0: the base's
    # child 1 holds the previous correction (none at these roots), the others directions
    assert (data["correction"][:, 2:].norm(dim=-1) > 0).all()
    assert set(data["episode_seed"].tolist()) <= {60_000, 60_001}
    assert json.loads((out / "info.json").read_text())["tasks"] == ["reach-v3"]
    saved = json.loads((out / "collect_siblings_config.json").read_text())
    assert saved["horizon"]["continuation"] == 2
    # branches of one root differ; the same options give the same file
    assert not torch.equal(data["states"][:, 0], data["states"][:, 2])
    again = collect_siblings(_small(tmp_path / "again"), progress=False)
    assert again["roots"] == 3
    assert torch.equal(load_siblings(tmp_path / "again")["states"], data["states"])
    with pytest.raises(FileExistsError, match="already exists"):
        collect_siblings(_small(out), progress=False)


def test_bad_options_and_folders_are_named(tmp_path):
    with pytest.raises(ValueError, match="num_expansions must be 1"):
        _small(tmp_path / "x", horizon=HorizonConfig(num_expansions=2)).validate()
    with pytest.raises(ValueError, match="roots_per_search"):
        _small(tmp_path / "x", roots_per_search=0).validate()
    with pytest.raises(ValueError, match="unknown task"):
        _small(tmp_path / "x", suite="reach,flying").validate()
    with pytest.raises(FileNotFoundError, match="not a `vlar collect-siblings` folder"):
        load_siblings(tmp_path)
    # an interrupted collection with other options is not resumed silently
    partial = tmp_path / "y.partial"
    partial.mkdir()
    (partial / "collect_siblings_config.json").write_text(json.dumps({"seed": 1}))
    with pytest.raises(FileExistsError, match="other options"):
        collect_siblings(_small(tmp_path / "y"), progress=False)


def test_a_collection_resumes_at_its_next_task(tmp_path, monkeypatch):
    from vlar_torchrl.trainers import siblings

    cfg = _small(tmp_path / "r", suite="reach,push")
    calls = []
    real = siblings._task

    def second_task_fails(cfg, task, index, spec):
        calls.append(task)
        if task.startswith("push"):
            raise KeyboardInterrupt
        return real(cfg, task, index, spec)

    monkeypatch.setattr(siblings, "_task", second_task_fails)
    with pytest.raises(KeyboardInterrupt):
        collect_siblings(cfg, progress=False)
    assert (tmp_path / "r.partial" / "task-000.safetensors").is_file()
    monkeypatch.setattr(siblings, "_task", lambda *a: calls.append(a[1]) or real(*a))
    info = collect_siblings(cfg, progress=False)
    assert [t.split("-v")[0] for t in calls] == ["reach", "push", "push"]
    assert info["roots"] == 6


def test_the_rank_loss_orders_siblings_by_their_labels():
    labels = torch.tensor([[0.1, 0.3, 0.2, float("nan")]])
    good = sibling_rank_loss(torch.tensor([[0.0, 4.0, 2.0, -9.0]]), labels)
    bad = sibling_rank_loss(torch.tensor([[4.0, 0.0, 2.0, 9.0]]), labels)
    assert good < 0.2 < 1.5 < bad  # three ordered pairs; the ended branch is no pair
    same = sibling_rank_loss(torch.zeros(1, 3, requires_grad=True), torch.ones(1, 3))
    assert same == 0 and same.requires_grad  # ties give no pair, and still a graph
    # leaf scores: the best value of the steps taken, 1 at success
    values = torch.tensor([[0.2, 0.9, 0.5], [0.3, 0.1, 0.0]])
    scores = torch.tensor([[0.1, 0.2, float("nan")], [0.1, 1.0, float("nan")]])
    assert leaf_scores(values, scores).tolist() == [pytest.approx(0.9), 1.0]
