"""The navigation benchmark runs and shows what the issue asks for (slow: a few synthetic drives)."""

from __future__ import annotations

import pytest
from roadseg_cli.benchmarks.navigation import bench_navigation


@pytest.mark.slow
def test_bench_navigation_quick_shows_smoother_better_than_filter_better_than_oxts():
    r = bench_navigation(quick=True)
    assert all(r["checks"].values()), r["checks"]
    assert r["consistency_filter"] > 0.98
    assert r["epochs_per_s"] > 0 and r["seconds_per_scan"] > 0
    assert "| 100 Hz | smoother |" in r["table_md"]
