"""Side-by-side tables and paired outcomes of evaluation runs."""

from __future__ import annotations

import pytest
from scipy.stats import binomtest
from vlar_torchrl.envs import MetaWorldConfig

from vlar_torchrl.evaluation import EvalConfig, evaluate
from vlar_torchrl.evaluation.compare import comparison_table, paired_outcomes, sign_test_p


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
