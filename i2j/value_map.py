"""The value map: a monotone correction of a network's reading, fitted on held-out frames.

A regression network trained with MSE reads a joint *compressed*: towards the middle of its
range near the range's ends, and smeared near a zone the image cannot resolve (tendon slack),
where the best it can do is that zone's mean and the jump to it is learnt as a slope. The error
is systematic — the same pose, the same error — so more frames do not average it away, and a
sensorless calibration would put it into the servo's gain. Measured on the simulated rig (a
144×96 ``fast`` model, 400 frames of another seed): joint b read with a gain of about 0.93 over
[−3.4, −0.6] rad, MAE 0.119 rad outside the slack; through a value map fitted on 300 held-out
frames, 0.059 (pixel nearest neighbours: 0.047).

The map is the isotonic (non-decreasing) regression of the true value on the predicted one
(pool-adjacent-violators), summarised by ``knots`` equal-count knots and interpolated linearly
between them; beyond the outer knots it continues with slope 1 (a reading past the held-out
frames' range is shifted, not clamped). It needs held-out frames with true labels: a validation
set, not the frames the network was trained on (those it fits too well to show the compression).
"""

from __future__ import annotations

import numpy as np

from i2j.errors import CheckpointError, TrainError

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


def check_value_map(vmap: dict, what: str = "value_map") -> tuple[np.ndarray, np.ndarray]:
    """The map's knots as arrays, or :class:`CheckpointError` for a malformed one."""
    try:
        x, y = np.asarray(vmap["x"], float), np.asarray(vmap["y"], float)
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(f"{what} is not {{'x': [...], 'y': [...]}}: the file is damaged or not from 'i2j train'") from None
    if (x.ndim != 1 or x.shape != y.shape or x.size < 2 or not (np.isfinite(x).all() and np.isfinite(y).all())
            or np.any(np.diff(x) <= 0) or np.any(np.diff(y) < 0)):
        raise CheckpointError(f"{what} is malformed ({x.size} knots; need ≥ 2 finite knots, x increasing, "
                              "y non-decreasing): the file is damaged or not from 'i2j train'")
    return x, y


def apply_value_map(values: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Readings [N] (rad) through the knots ``x``, ``y``: linear between, slope 1 beyond."""
    v = np.asarray(values, float)
    out = np.interp(v, x, y)
    lo, hi = v < x[0], v > x[-1]
    out[lo] = y[0] + (v[lo] - x[0])
    out[hi] = y[-1] + (v[hi] - x[-1])
    return out
