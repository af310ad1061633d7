"""``i2j bench filter`` in a few simulated seconds: it runs, and its figures mean what they say."""

from __future__ import annotations

import argparse

import pytest

pytest.importorskip("rig.sim.servo", reason="the simulated rig (rig.sim) is not in this checkout")


def test_bench_filter_quick_run_reports_its_figures():
    from controller.bench_filter import make_stream
    from i2j.cli.bench import bench_filter

    out = bench_filter(argparse.Namespace(quick=True, json=True))
    for k in ("rmse_raw", "rmse_filtered", "ratio", "us_per_step", "burst_longest_beyond_3sigma_filtered"):
        assert k in out and out[k] == out[k], k
    assert out["ratio"] == pytest.approx(out["rmse_filtered"] / out["rmse_raw"])
    assert out["quick"] and out["frames"] == 600
    # Deterministic streams: the same seed gives the same truth and readings.
    a, b = make_stream(2.0, seed=3), make_stream(2.0, seed=3)
    assert (a.truth == b.truth).all() and [r and r.q for r in a.readings] == [r and r.q for r in b.readings]
