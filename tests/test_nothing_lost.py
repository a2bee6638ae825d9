"""Nothing lost, nothing silently wrong (issue 46): saving never deletes what it did not
write, a saved reasoner holds every folder it loads, a spec that disagrees with its
reasoner is refused, set-up errors stop a run before its first episode, and the faults
of the command line end in one line with exit status 2."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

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
    assert SpecReasoner.from_pretrained(folder).reasoner_spec.planner.horizon.horizon == 2
    paper = {"planner": {"type": "paper", "search": {"max_depth": 1}}}
    with pytest.raises(ValueError, match=r"planner.type \(spec 'paper', reasoner HorizonPlanner"):
        save_reasoner(reasoner, tmp_path / "other", spec=paper, task="reach")


# ------------------------------------------------------------------ 4. set-up errors
def _eval(capsys, *argv):
    from vlar_torchrl.cli import main

    capsys.readouterr()
    code = main(
        [
            "eval",
            "--num-envs",
            "1",
            "--env.max-steps",
            "10",
            "--env.no-render",
            "--no-log-images",
            *argv,
        ]
    )
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _eval_policy(capsys, out, policy, args, suite, episodes):
    """``vlar eval`` of ``policy`` with ``args`` on ``episodes`` layouts of ``suite``."""
    argv = ["--policy", policy, "--policy-args", json.dumps(args), "--suite", suite]
    return _eval(capsys, *argv, "--episodes", str(episodes), "--out", str(out))


@pytest.mark.parametrize("part", ["world_model", "prior", "base"])
def test_a_part_that_cannot_serve_a_task_stops_the_run_before_its_first_episode(
    tmp_path, capsys, part
):
    parts = _parts(tmp_path / "parts", tasks=("reach",))  # trained on reach alone
    args = {"world_model": str(parts / "wm"), "value": str(parts / "v")}
    if part == "prior":
        args = {"prior": str(_per_task_prior(parts / "task-prior", ["reach"]))}
    if part == "base":
        args = {
            "base": "visuomotor",
            "base_args": {"path": str(parts / "rollout")},
            "rollout_policy": "drifting-expert",
        }
    out = tmp_path / "run"
    code, stdout, err = _eval_policy(capsys, out, "reasoner", args, "reach,push", 1)
    assert code == 2, stdout + err
    line = err.strip()
    assert "\n" not in line and "Traceback" not in err
    role = {"world_model": "world model", "prior": "prior", "base": "base policy"}[part]
    assert f"the reasoner's {role}" in line and "cannot serve task(s) push-v3" in line
    assert "out of --suite" in line
    assert not out.exists()  # nothing written


def _per_task_prior(folder, tasks):
    """A saved per-task KDE prior over the instructions of ``tasks``."""
    from vlar_torchrl.prior import KDEPriorConfig

    points = {instruction_for(t): torch.rand(40, 4) * 2 - 1 for t in tasks}
    KDEPrior(points, KDEPriorConfig(per_task=True)).save_pretrained(folder)
    return folder


@pytest.mark.parametrize(
    "fault, reason",
    [
        ("raise_seed", "RuntimeError: simulated simulator failure on layout 1"),
        ("nan_seed", "ValueError: action [nan, nan, nan, nan] for reach-v3 holds NaN or inf"),
        ("shape_seed", "ValueError: action for reach-v3 must have shape (4,) per env"),
    ],
)
def test_episode_faults_stay_per_episode_and_their_reasons_are_printed(
    tmp_path, capsys, fault, reason
):
    from vlar_torchrl.cli import main

    out = tmp_path / "run"
    code, stdout, err = _eval_policy(
        capsys, out, "crash_policy:make_policy", {fault: 1}, "reach", 3
    )
    assert code == 0, err
    lines = [line for line in stdout.splitlines() if line.startswith("errors:")]
    assert len(lines) == 1  # one line per distinct cause
    assert lines[0].startswith(f"errors: 1 episode(s) of reach-v3 failed to run: {reason}")
    results = json.loads((out / "results.json").read_text())
    assert results["overall"]["errors"] == 1 and results["overall"]["episodes"] == 3
    (cause,) = results["error_causes"]
    assert cause["cause"].startswith(reason) and cause["tasks"] == ["reach-v3"]
    capsys.readouterr()
    assert main(["inspect", str(out)]) == 0
    shown = capsys.readouterr().out
    assert f"failed to run: {reason}" in shown and "this was not a reasoner run" in shown


def test_a_reasoner_run_whose_episodes_all_failed_is_not_called_another_policy(tmp_path, capsys):
    from vlar_torchrl.cli import main

    out = tmp_path / "run"
    args = {"base": "crash_policy:make_policy", "base_args": {"raise_seed": 0}}
    code, stdout, err = _eval_policy(capsys, out, "reasoner", args, "reach", 1)
    assert code == 0, err
    assert stdout.count("failed to run") == 1
    capsys.readouterr()
    assert main(["inspect", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "simulated simulator failure on layout 0" in shown
    assert "every episode failed to run" in shown and "not a reasoner run" not in shown


# ------------------------------------------------------------------ 5. required options
@pytest.mark.parametrize(
    "policy, args, where",
    [
        ("visuomotor", {}, "--policy-args"),
        ("reasoner", {"base": "visuomotor"}, "the reasoner's base_args"),
        ("reasoner", {"rollout_policy": "visuomotor"}, "the reasoner's rollout_policy_args"),
    ],
)
def test_a_missing_required_option_is_one_line_before_anything_runs(
    tmp_path, capsys, policy, args, where
):
    out = tmp_path / "run"
    code, stdout, err = _eval_policy(capsys, out, policy, args, "reach", 1)
    assert code == 2
    assert err.strip() == (
        f"vlar: error: policy 'visuomotor' needs option(s) 'path': give them in {where} "
        '(e.g. {"path": "..."})'
    )
    assert not out.exists()


def test_a_spec_missing_a_required_option_is_refused_before_building():
    from vlar_torchrl.components import ReasonerSpec

    spec = ReasonerSpec.from_dict({"base": {"policy": "visuomotor"}})
    with pytest.raises(ValueError, match="policy 'visuomotor' needs option\\(s\\) 'path'"):
        spec.build("reach")


# ------------------------------------------------------------------ 6. an unwritable --out
@pytest.fixture
def unwritable(tmp_path):
    """A folder this process cannot write into: one without write permission, or, for
    root (whom permissions do not stop), a read-only file system."""
    if os.geteuid() != 0:
        folder = tmp_path / "locked"
        folder.mkdir()
        folder.chmod(0o555)
        yield folder
        folder.chmod(0o755)
    elif os.path.isdir("/sys"):  # sysfs: no folder can be made there, not even by root
        yield Path("/sys")
    else:
        pytest.skip("no unwritable folder for root here")


@pytest.mark.parametrize("command", ["eval", "collect"])
def test_an_unwritable_out_is_one_line(unwritable, capsys, command):
    from vlar_torchrl.cli import main

    out = unwritable / "vlar-run"
    argv = ["--suite", "reach", "--env.max-steps", "10", "--out", str(out)]
    argv += ["--episodes", "1"] if command == "eval" else ["--episodes-per-task", "1"]
    capsys.readouterr()
    assert main([command, *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    assert err.startswith(f"vlar: error: --out {out}: cannot write into {unwritable}")
    assert "choose a folder you can write to" in err
    assert not out.exists()


def test_an_out_below_a_file_is_one_line(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    code, _, err = _eval(
        capsys,
        "--suite",
        "reach",
        "--episodes",
        "1",
        "--out",
        str(tmp_path / "file" / "run"),
    )
    assert code == 2
    assert err.strip() == (
        f"vlar: error: --out {tmp_path / 'file' / 'run'}: {tmp_path / 'file'} is a file, "
        "not a folder; choose another --out"
    )


# ------------------------------------------------------------------ 7. corrupt weights
@pytest.mark.parametrize("part", ["rollout", "v", "wm"])
def test_a_truncated_weights_file_is_named_not_taken_for_a_retrained_part(tmp_path, part):
    from vlar_torchrl.trainers.stage_graph import Stage, StaleStageError, plan, record_start

    run = tmp_path / "run"
    parts = _parts(run / "parts")
    out = run / "search-episodes"
    inputs = tuple((name, parts / name) for name in ("rollout", "v", "wm"))
    stage = Stage("collect-search-episodes", out, inputs=inputs, options={"episodes": 1})
    record_start(run, stage)  # recorded as it started
    out.mkdir()
    weights = parts / part / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-100])  # truncated
    with pytest.raises(StaleStageError) as err:
        plan([stage], run)
    assert f"{weights} is corrupt or truncated" in str(err.value)
    assert "changed since" not in str(err.value)
    assert out.is_dir()  # the episodes are kept


# ------------------------------------------------------------------ 8. multiprocess collectors
_COLLECTOR_SCRIPT = """
import sys
from functools import partial

from torchrl.collectors import MultiSyncCollector
from vlar_torchrl.envs import make_env
from vlar_torchrl.policies import DriftingExpert
from vlar_torchrl.reasoner import VLAReasoner
from vlar_torchrl.search.horizon import HorizonConfig, HorizonPlanner
from vlar_torchrl.values import OracleRewardValue
from vlar_torchrl.world_models import SimulatorWorldModel

if __name__ == "__main__":
    picklable = sys.argv[1] == "partial"
    world_env = dict(render=False, return_sim_state=True, terminate_on_success=True,
                     steps_after_success=0)
    if picklable:  # the README's example, its env factory a partial
        factory = partial(make_env, "push", **world_env)
    else:  # the README's example as it was, with a lambda
        factory = lambda: make_env("push", **world_env)  # noqa: E731
    base_policy = DriftingExpert("push")
    world_model = SimulatorWorldModel(factory)
    config = HorizonConfig(horizon=2, continuation=2, num_children=2, num_expansions=1)
    planner = HorizonPlanner(world_model, OracleRewardValue(), config, rollout_policy=base_policy)
    reasoner = VLAReasoner(base_policy, planner=planner)
    try:
        collector = MultiSyncCollector(
            [partial(make_env, "push", render=False, return_sim_state=True)] * 2,
            reasoner,
            frames_per_batch=4,
            total_frames=8,
        )
    except Exception as err:
        print(f"REFUSED {type(err).__name__}: {err}")
        sys.exit(3)
    frames = 0
    for batch in collector:
        frames += batch.numel()
        assert batch["reasoner", "searched"].any()
    collector.shutdown()
    print(f"FRAMES {frames}")
"""


@pytest.mark.parametrize("factory", ["partial", "lambda"])
def test_the_readme_reasoner_in_a_multisync_collector_works_or_is_refused_at_once(
    tmp_path, factory
):
    import subprocess
    import sys
    import time

    script = tmp_path / "collect.py"
    script.write_text(_COLLECTOR_SCRIPT)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    start = time.time()
    done = subprocess.run(
        [sys.executable, str(script), factory],
        capture_output=True,
        text=True,
        timeout=400,
        env=env,
        cwd=tmp_path,
    )  # never a hang
    if factory == "partial":
        assert done.returncode == 0, done.stdout + done.stderr
        assert "FRAMES 8" in done.stdout
    else:
        assert done.returncode == 3, done.stdout + done.stderr
        line = next(x for x in done.stdout.splitlines() if x.startswith("REFUSED"))
        assert line.startswith(
            "REFUSED UnpicklableFactoryError: SimulatorWorldModel's env "
            "factory <lambda> cannot be pickled"
        )
        assert "functools.partial(make_env" in line
        assert time.time() - start < 120  # before any worker started


def test_a_reasoner_built_from_a_spec_pickles_and_a_lambda_one_still_deep_copies():
    import copy
    import functools
    import pickle

    from vlar_torchrl.envs import make_env

    from vlar_torchrl.components import ReasonerSpec
    from vlar_torchrl.world_models import SimulatorWorldModel
    from vlar_torchrl.world_models.simulator import UnpicklableFactoryError

    spec = ReasonerSpec.from_dict({"planner": {"type": "horizon", "horizon": TINY_HORIZON}})
    reasoner = spec.build("reach")
    # it remembers its spec as reasoner_spec: TorchRL's collectors read policy.spec as the
    # policy's output spec
    assert reasoner.reasoner_spec == spec and not hasattr(reasoner, "spec")
    from torchrl.collectors import Collector

    env_fn = functools.partial(make_env, "reach", render=False, return_sim_state=True)
    collector = Collector(env_fn, reasoner, frames_per_batch=2, total_frames=2)
    assert next(iter(collector))["reasoner", "searched"].shape == (2,)
    collector.shutdown()
    again = pickle.loads(pickle.dumps(reasoner))  # its simulator's env factory is a partial
    assert torch.equal(_actions(again), _actions(reasoner))
    model = SimulatorWorldModel(lambda: make_env("reach", render=False, return_sim_state=True))
    copy.deepcopy(model)  # a lambda factory: copies as before
    with pytest.raises(UnpicklableFactoryError, match="functools.partial"):
        pickle.dumps(model)


# ------------------------------------------------------------------ 9. one way to save any reasoner
_RELOAD_SCRIPT = """
import sys

import torch
from tensordict import TensorDict
from vlar_torchrl.envs import MetaWorldConfig, make_batched_env

from vlar_torchrl.reasoner import VLAReasoner

folder, out = sys.argv[1], sys.argv[2]
reasoner = VLAReasoner.from_pretrained(folder)
actions = []
for seed in (4, 5):
    env = make_batched_env("reach", 1, MetaWorldConfig(render=False, max_steps=20))
    td = env.reset(TensorDict({"episode_seed": torch.tensor([[seed]])}, [1]))
    actions.append(env.rollout(4, reasoner, tensordict=td, auto_reset=False)["action"])
torch.save(actions, out)
"""


def _by_hand(parts):
    """The README's way: the parts built, then put together."""
    import functools

    from vlar_torchrl.envs import make_env

    from vlar_torchrl.policies import DriftingExpert
    from vlar_torchrl.reasoner import VLAReasoner
    from vlar_torchrl.search.horizon import HorizonConfig, HorizonPlanner
    from vlar_torchrl.world_models import SimulatorWorldModel

    base = DriftingExpert("reach", seed=3)
    world_model = SimulatorWorldModel(
        functools.partial(
            make_env,
            "reach",
            render=False,
            return_sim_state=True,
            terminate_on_success=True,
            steps_after_success=0,
        )
    )
    value = ProgressValue.from_pretrained(parts / "v").eval()
    rollout = VisuomotorPolicy.from_pretrained(parts / "rollout")
    planner = HorizonPlanner(
        world_model,
        value,
        HorizonConfig(**TINY_HORIZON),
        rollout_policy=rollout,
    )
    return VLAReasoner(base, planner=planner)


def test_every_reasoner_however_built_saves_whole_and_reloads_in_a_new_process(tmp_path):
    import subprocess
    import sys

    from vlar_torchrl.policies import load_policy_factory
    from vlar_torchrl.policies.registry import parse_json_object

    parts = _parts(tmp_path / "parts")
    options = {
        "base_args": {"seed": 3},
        "value": str(parts / "v"),
        "prior": str(parts / "prior"),
        "horizon": TINY_HORIZON,
        "rollout_policy": "visuomotor",
        "rollout_policy_args": {"path": str(parts / "rollout")},
    }
    yaml_file = tmp_path / "reasoner.yaml"
    import yaml

    yaml_file.write_text(yaml.safe_dump(options))
    factory = load_policy_factory("reasoner")
    env = make_batched_env("reach", 1, MetaWorldConfig(render=False, return_sim_state=True))
    built = {
        "by-hand": _by_hand(parts),
        "json": factory("reach", env, **json.loads(json.dumps(options))),
        "yaml": factory("reach", env, **parse_json_object(str(yaml_file))),
    }
    script = tmp_path / "reload.py"
    script.write_text(_RELOAD_SCRIPT)
    environ = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    for name, reasoner in built.items():
        expected = [_actions(reasoner, seed) for seed in (4, 5)]
        folder = tmp_path / f"saved-{name}"
        reasoner.save_pretrained(folder)
        assert str(tmp_path / "parts") not in (folder / "config.json").read_text(), name
        out = tmp_path / f"{name}.pt"
        done = subprocess.run(
            [sys.executable, str(script), str(folder), str(out)],
            capture_output=True,
            text=True,
            timeout=300,
            env=environ,
        )
        assert done.returncode == 0, done.stderr
        for got, want in zip(torch.load(out), expected):
            assert torch.equal(got, want), name
    # the three ways are one reasoner: the same actions
    first = [_actions(built["by-hand"], seed) for seed in (4, 5)]
    assert all(
        torch.equal(a, b) for a, b in zip(first, [_actions(built["json"], s) for s in (4, 5)])
    )


def test_a_part_no_spec_describes_is_refused_by_name(tmp_path):
    from tensordict.nn import TensorDictModule
    from torch import nn

    from vlar_torchrl.reasoner import VLAReasoner

    reasoner = _by_hand(_parts(tmp_path / "parts"))
    net = TensorDictModule(nn.Linear(39, 4), [("observation", "state")], ["action"])
    hand = VLAReasoner(net, planner=reasoner.planner)
    with pytest.raises(ValueError, match="its base policy is a TensorDictModule, which no spec"):
        hand.save_pretrained(tmp_path / "saved")
    assert not (tmp_path / "saved").exists()
