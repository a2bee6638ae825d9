"""Side-by-side tables and paired outcomes of evaluation runs."""

from __future__ import annotations

import json

import pytest
from scipy.stats import binomtest
from vlar_torchrl.envs import MetaWorldConfig

from vlar_torchrl.evaluation import EvalConfig, ReportConfig, evaluate, summarise, write_report
from vlar_torchrl.evaluation.compare import comparison_table, paired_outcomes, sign_test_p
from vlar_torchrl.evaluation.mcap_log import EpisodeLogWriter
from vlar_torchrl.evaluation.pairing import PairingError, pair_episodes


@pytest.mark.parametrize("fixed,broken", [(11, 1), (8, 2), (3, 3), (0, 5), (7, 0)])
def test_sign_test_matches_scipy(fixed, broken):
    expected = binomtest(fixed, fixed + broken, 0.5).pvalue
    assert sign_test_p(fixed, broken) == pytest.approx(expected)
    assert sign_test_p(0, 0) == 1.0


def _run(tmp_path, name, policy, args="{}", seed=0):
    return evaluate(
        EvalConfig(
            policy=policy,
            policy_args=args,
            suite="reach",
            episodes=3,
            seed=seed,
            num_envs=3,
            log_images=False,
            out=tmp_path / name,
            env=MetaWorldConfig(render=False, max_steps=80),
        ),
        progress=False,
    )


def test_paired_outcomes_and_table(tmp_path):
    expert = _run(tmp_path, "expert", "expert")
    weak = _run(tmp_path, "weak", "drifting-expert", '{"position_drift": 0.15}')
    paired = paired_outcomes(tmp_path / "weak", tmp_path / "expert")
    assert paired["pairs"] == 3
    wins_weak, wins_expert = weak["overall"]["successes"], expert["overall"]["successes"]
    assert paired["fixed"] - paired["broken"] == wins_expert - wins_weak
    table = comparison_table({"weak": weak, "expert": expert})
    assert "reach-v3" in table and "overall" in table
    _run(tmp_path, "other-seeds", "expert", seed=100)
    with pytest.raises(ValueError, match="same --seed"):
        paired_outcomes(tmp_path / "expert", tmp_path / "other-seeds")


def _summary(task, index, outcome, seed=0):
    """An episode summary as the runner logs it; ``outcome`` S(uccess), F(ail), E(rror)."""
    summary = {
        "episode": f"{task}/{index}",
        "task": task,
        "episode_index": index,
        "episode_seed": seed + index,
        "policy": "drifting-expert",
        "attempts": 1,
        "success": outcome == "S",
        "length": 10,
        "first_success_step": None,
        "wall_time_s": 0.1,
        "return": 0.0,
    }
    if outcome == "E":  # a job that failed twice: logged as a failure with its reason
        summary.update(attempts=2, length=0, wall_time_s=0.0, error="worker process died")
    return summary


def _logged_run(folder, outcomes: str, drift: float, seed=0):
    """A run folder as `vlar eval` writes it (config.json, results.json, eval.mcap) of
    reach-v3 and push-v3, one outcome letter per episode, without running episodes."""
    tasks = ["reach-v3", "push-v3"]
    episodes = [
        _summary(t, i, outcomes[4 * k + i], seed) for k, t in enumerate(tasks) for i in range(4)
    ]
    folder.mkdir()
    config = {
        "policy": "drifting-expert",
        "policy_args": json.dumps({"position_drift": drift}),
        "suite": ",".join(tasks),
        "episodes": 4,
        "seed": seed,
        "out": str(folder),
    }
    (folder / "config.json").write_text(json.dumps(config))
    results = summarise(episodes, tasks)
    (folder / "results.json").write_text(json.dumps({**results, "config": config}))
    with EpisodeLogWriter(folder / "eval.mcap") as log:
        for summary in episodes:
            log.write_summary(summary)
    return results


def test_errored_episodes_are_paired_alike_in_comparison_and_report(tmp_path):
    # layout push-v3/0 errored in the base run, reach-v3/3 in the other: both left out
    base = _logged_run(tmp_path / "base", "SSFFESFS", drift=0.0)
    other = _logged_run(tmp_path / "other", "SFSESSSF", drift=0.1)
    assert (base["overall"]["errors"], other["overall"]["errors"]) == (1, 1)

    paired = paired_outcomes(tmp_path / "base", tmp_path / "other")  # comparison.txt's
    # pairs: reach 0-2 and push 1-3; fixed reach-v3/2, push-v3/2; broken reach-v3/1, push-v3/3
    assert paired == {"pairs": 6, "fixed": 2, "broken": 2, "p": 1.0}
    assert "overall" in comparison_table({"base": base, "other": other})

    out = tmp_path / "report"
    write_report(ReportConfig(runs=[tmp_path / "base", tmp_path / "other"], out=out))
    data = json.loads((out / "report.json").read_text())["paired"]["other"]
    assert data["overall"] == paired and data["errors_left_out"] == 2
    md = (out / "report.md").read_text()
    assert "| other | 6 | 2 | 2 | 1 |" in md  # report.md's row: the same counts
    assert "Left out: episodes that crashed in either run (other: 2)." in md


def test_pair_episodes_rules():
    base = [_summary("reach-v3", i, o) for i, o in enumerate("SFFE")]
    other = [_summary("reach-v3", i, o) for i, o in enumerate("FSES")]
    paired = pair_episodes(base, other)
    assert paired["overall"] == {"pairs": 2, "fixed": 1, "broken": 1, "p": 1.0}
    assert paired["tasks"]["reach-v3"] == paired["overall"] and paired["errors_left_out"] == 2
    assert pair_episodes(base, [])["overall"]["pairs"] == 0
    shifted = [_summary("reach-v3", i, "S", seed=100) for i in range(2)]
    with pytest.raises(PairingError, match="reach-v3/0 ran layout seed 0 in a but 100 in b"):
        pair_episodes(base, shifted, "a", "b")
