"""bench/main_table.py pairs its report against the base that ran, whichever columns ran."""

from __future__ import annotations

from bench_scripts import load_bench_script


def _module():
    return load_bench_script("main_table")


def test_the_report_pairs_against_the_base_alone():
    baseline = _module().report_baseline
    every = [folder for folder, _ in _module().SETTINGS]
    assert every[baseline(every)] == "bc/eval-base"  # after the expert's reference row
    # the expert skipped: BC alone is first
    assert baseline(["bc/eval-base", "bc/eval-reasoner", "bc/eval-reasoner-oracle"]) == 0
    assert baseline(["bc/eval-base"]) == 0  # BC alone ran (it used to fail: baseline 1)
    act = ["act-eval/eval-base", "act-eval/eval-reasoner-learned"]
    assert baseline(act) == 0
    assert baseline(["bc/eval-expert", *act]) == 1
