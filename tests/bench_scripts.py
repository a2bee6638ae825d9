"""The scripts of ``bench/`` as modules, for the tests of their helpers.

``bench/`` is not a package: a script is loaded from its file and registered under its
name (so its dataclasses resolve), with ``bench/`` on ``sys.path`` for the scripts it
imports in turn (``search_table`` imports ``peers``).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"


def load_bench_script(name: str):
    """``bench/<name>.py`` as the module ``name`` (loaded once)."""
    if name not in sys.modules:
        if str(BENCH) not in sys.path:
            sys.path.insert(0, str(BENCH))
        spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]
