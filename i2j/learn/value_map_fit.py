"""The value map's fit (:mod:`i2j.sensor.value_map` says what the map is and applies it): the
isotonic regression of the true value on the predicted one, summarised by equal-count knots."""

from __future__ import annotations

import numpy as np

from i2j.errors import TrainError

#: knots that `i2j train --value-map` uses when asked without a number
DEFAULT_KNOTS = 20
#: held-out samples a knot needs at least
MIN_PER_KNOT = 10


def isotonic(y: np.ndarray) -> np.ndarray:
    """The non-decreasing sequence nearest to ``y`` [N] in least squares (pool adjacent violators)."""
    vals: list[float] = []
    counts: list[int] = []
    for v in np.asarray(y, float):
        vals.append(float(v))
        counts.append(1)
        while len(vals) > 1 and vals[-2] > vals[-1]:
            n = counts[-2] + counts[-1]
            vals[-2:] = [(vals[-2] * counts[-2] + vals[-1] * counts[-1]) / n]
            counts[-2:] = [n]
    return np.repeat(vals, counts)


def fit_value_map(pred: np.ndarray, truth: np.ndarray, knots: int = DEFAULT_KNOTS) -> dict:
    """``{"x": [K] predicted rad, "y": [K] true rad}`` from held-out predictions and truths [N].

    K ≤ ``knots`` (fewer where there are fewer than ``MIN_PER_KNOT`` samples a knot, or where
    knots coincide); ``x`` strictly increasing, ``y`` non-decreasing.
    """
    pred, truth = np.asarray(pred, float).ravel(), np.asarray(truth, float).ravel()
    if pred.shape != truth.shape or pred.size < 2 * MIN_PER_KNOT:
        raise TrainError(f"a value map needs at least {2 * MIN_PER_KNOT} held-out samples with truths, "
                         f"got {pred.size}: give a larger --val-range")
    if not (np.isfinite(pred).all() and np.isfinite(truth).all()):
        raise TrainError("a value map needs finite predictions and truths")
    k = int(max(2, min(knots, pred.size // MIN_PER_KNOT)))
    order = np.argsort(pred, kind="stable")
    x, iso = pred[order], isotonic(truth[order])
    parts = np.array_split(np.arange(pred.size), k)
    kx = np.array([x[p].mean() for p in parts])
    ky = np.array([iso[p].mean() for p in parts])
    keep = np.concatenate([[True], np.diff(kx) > 1e-9])
    return {"x": [float(v) for v in kx[keep]], "y": [float(v) for v in np.maximum.accumulate(ky[keep])]}
