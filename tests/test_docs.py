"""Every docstring example runs and prints what it shows."""

from __future__ import annotations

import doctest
import importlib
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_OF = {
    "vlar_torchrl": "vlar_torchrl",
    "envs": "vlar_torchrl.envs",
    "trainers": "vlar_torchrl.trainers",
}


def _modules_with_examples():
    for folder, package in PACKAGE_OF.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            if ">>>" not in path.read_text():
                continue
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            yield ".".join((package, *parts))


MODULES = list(_modules_with_examples())


def test_examples_are_found():
    assert "vlar_torchrl.search.planner" in MODULES and "vlar_torchrl.reasoner" in MODULES


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # examples that write files write them here
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # and their mkdtemp() folders
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0
    assert result.failed == 0, f"{result.failed} docstring example(s) of {name} failed"
