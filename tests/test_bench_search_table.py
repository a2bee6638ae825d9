"""bench/search_table.py's run names and stored options: a setting at the defaults is
the default run (it used to be refused as another configuration)."""

from __future__ import annotations

import pytest
from bench_scripts import load_bench_script


def _module():
    return load_bench_script("search_table")  # it imports bench/peers.py


def test_a_setting_at_the_defaults_is_the_default_run():
    table = _module()
    for options in (
        {"horizon": {"continuation": 16}},
        {"horizon": {"num_expansions": 1, "max_depth": 1}},
    ):
        assert table.run_name(options, 0.0) == "default"
        assert table.explicit(options) == {}
    other = {"horizon": {"continuation": 24, "num_children": 8}, "search_every": 2}
    assert table.explicit(other) == {"horizon": {"continuation": 24}, "search_every": 2}
    assert table.run_name(other, 0.0) == "every-2_continuation-24"
    # every setting of every ablation stores only what differs from the defaults
    for settings in table.ABLATIONS.values():
        for _, options in settings:
            horizon = table.explicit(options).get("horizon", {})
            defaults = table.HorizonConfig()
            assert all(
                (tuple(v) if isinstance(v, list) else v) != getattr(defaults, k)
                for k, v in horizon.items()
            )


def test_settings_select_a_subset_in_the_ablations_order_and_refuse_unknown_names():
    table = _module()
    chosen = table.select_settings(table.ABLATIONS["continuation"], ["R-56", "R-16"])
    assert [name for name, _ in chosen] == ["R-16", "R-56"]
    with pytest.raises(SystemExit, match="R-17"):
        table.select_settings(table.ABLATIONS["continuation"], ["R-17"])
