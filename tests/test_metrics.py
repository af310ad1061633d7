"""Metrics against values computed by hand; k-fold splits without shuffling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from i2j.evaluate.metrics import (
    METRIC_KEYS,
    MetricsError,
    coverage_curve,
    error_histogram,
    joint_metrics,
    kfold_indices,
    overall,
    per_joint,
)


def test_joint_metrics_by_hand():
    truth = np.array([0.0, 1.0, -1.0, 2.0, 0.5])
    pred = np.array([0.01, 1.1, -1.2, 2.0, 0.46])
    sigma = np.array([0.02, 0.04, 0.15, 0.01, 0.01])
    # errors: 0.01, 0.1, -0.2, 0, -0.04 ; |e|: .01 .1 .2 0 .04
    m = joint_metrics(pred, sigma, truth)
    assert set(METRIC_KEYS) <= set(m)
    assert m["mae"] == pytest.approx((0.01 + 0.1 + 0.2 + 0 + 0.04) / 5)
    assert m["mse"] == pytest.approx((0.0001 + 0.01 + 0.04 + 0 + 0.0016) / 5)
    assert m["rmse"] == pytest.approx(math.sqrt(m["mse"]))
    assert m["max"] == pytest.approx(0.2)
    assert m["lt_0.05"] == pytest.approx(3 / 5)  # .01, 0, .04
    assert m["gt_0.15"] == pytest.approx(1 / 5)  # .2
    # 1σ: .01<=.02 yes, .1<=.04 no, .2<=.15 no, 0<=.01 yes, .04<=.01 no -> 2/5
    assert m["cover_1s"] == pytest.approx(2 / 5)
    # 2σ: yes, no (.1 > .08), yes (.2 <= .3), yes, no (.04 > .02) -> 3/5
    assert m["cover_2s"] == pytest.approx(3 / 5)
    assert m["bias"] == pytest.approx((0.01 + 0.1 - 0.2 + 0 - 0.04) / 5)
    assert m["median"] == pytest.approx(0.04)
    assert m["count"] == 5 and m["dropped"] == 0


def test_threshold_edges_are_strict():
    m = joint_metrics([0.05, 0.15, 0.0], None, [0.0, 0.0, 0.0])
    assert m["lt_0.05"] == pytest.approx(1 / 3)  # 0.05 itself is not < 0.05
    assert m["gt_0.15"] == 0.0  # 0.15 itself is not > 0.15


def test_no_sigma_and_missing_values_are_safe():
    m = joint_metrics([0.1, np.nan, 0.3], None, [0.0, 0.0, np.nan])
    assert m["count"] == 1 and m["dropped"] == 2
    assert m["mae"] == pytest.approx(0.1)
    assert math.isnan(m["cover_1s"]) and math.isnan(m["cover_2s"])
    # σ given for only some samples: coverage over those
    m = joint_metrics([0.1, 0.2], [np.nan, 0.3], [0.0, 0.0])
    assert m["cover_1s"] == 1.0
    empty = joint_metrics([], None, [])
    assert empty["count"] == 0 and math.isnan(empty["mae"])


def test_shape_mismatches_refused():
    with pytest.raises(MetricsError, match="3 values but truth 2"):
        joint_metrics([1, 2, 3], None, [1, 2])
    with pytest.raises(MetricsError, match="sigma has 1"):
        joint_metrics([1, 2], [1], [1, 2])
    with pytest.raises(MetricsError, match=r"shape \(2, 2\)"):
        joint_metrics(np.zeros((2, 2)), None, np.zeros((2, 2)))


def test_per_joint_and_overall():
    pred = np.array([[0.0, 1.0], [0.1, 1.5]])
    truth = np.array([[0.0, 1.2], [0.0, 1.5]])
    pj = per_joint(pred, None, truth, ["a", "b"])
    assert pj["a"]["mae"] == pytest.approx(0.05) and pj["b"]["mae"] == pytest.approx(0.1)
    assert overall(pred, None, truth)["mae"] == pytest.approx(0.075)
    with pytest.raises(MetricsError, match="joints"):
        per_joint(pred, None, truth, ["a"])


def test_coverage_curve():
    rng = np.random.default_rng(0)
    sigma = np.full(20000, 0.1)
    err = rng.normal(0, 0.1, sigma.size)  # a calibrated sensor
    for row in coverage_curve(err, sigma):
        assert row["measured"] == pytest.approx(row["gaussian"], abs=0.015)
    over = coverage_curve(err, sigma / 2, ks=[2.0])[0]  # overconfident: 2σ holds only ~68 %
    assert over["measured"] == pytest.approx(0.683, abs=0.015)


def test_error_histogram():
    h = error_histogram([-0.3, -0.01, 0.01, 0.02, 0.5], bins=4, limit=0.2)
    assert h["edges"] == pytest.approx([-0.2, -0.1, 0.0, 0.1, 0.2])
    assert h["counts"] == [1, 1, 2, 1]  # out-of-range errors land in the outer bins
    assert sum(h["share"]) == pytest.approx(1.0)
    ha = error_histogram([-0.3, 0.01, 0.07], bins=2, absolute=True, limit=0.1)
    assert ha["edges"] == pytest.approx([0.0, 0.05, 0.1]) and ha["counts"] == [1, 2]


@pytest.mark.parametrize("n,k", [(10, 10), (23, 10), (800, 10), (7, 3)])
def test_kfold_contiguous_disjoint_covering(n, k):
    folds = kfold_indices(n, k)
    assert len(folds) == k
    tests = [te for _, te in folds]
    assert np.array_equal(np.concatenate(tests), np.arange(n))  # in order, covering, disjoint
    for tr, te in folds:
        assert np.array_equal(te, np.arange(te[0], te[-1] + 1))  # contiguous
        assert len(np.intersect1d(tr, te)) == 0 and len(tr) + len(te) == n
        assert np.array_equal(np.sort(np.concatenate([tr, te])), np.arange(n))
    sizes = [len(te) for te in tests]
    assert max(sizes) - min(sizes) <= 1 and sizes == sorted(sizes, reverse=True)  # as KFold: big folds first


def test_kfold_refusals():
    with pytest.raises(MetricsError, match="k ≥ 2"):
        kfold_indices(10, 1)
    with pytest.raises(MetricsError, match="cannot make 10 folds"):
        kfold_indices(5, 10)
