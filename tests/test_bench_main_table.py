"""bench/main_table.py pairs its report against the base that ran, whichever columns ran."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _module():
    if "main_table" not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            "main_table", ROOT / "bench" / "main_table.py"
        )
        module = importlib.util.module_from_spec(spec)
        sys.modules["main_table"] = module
        spec.loader.exec_module(module)
    return sys.modules["main_table"]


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
