"""Drift fits: how a model's readings moved against the truth over a block of frames, per joint —
a line ``true ≈ a + k·predicted``, or an offset each side of a split (each tendon drifts on its
own; stored as a two-knot value map). Used by session adaptation and by training's forward split.
Closed-form; angles in rad."""

from __future__ import annotations

import numpy as np

from i2j.sensor.value_map import apply_value_map


def fit_affine(pred: np.ndarray, truth: np.ndarray, prior: float = 2.0) -> tuple[float, float]:
    """``(a, k)`` minimising Σ(truth − a − k·pred)² + prior·(n_scale²·(k−1)² + a²) for one joint.

    The prior is scaled by the spread of ``pred`` so it counts like ``prior`` frames.
    """
    pred = np.asarray(pred, float)
    truth = np.asarray(truth, float)
    var = max(float(np.mean(pred ** 2)), 1e-6)
    A = np.stack([np.ones_like(pred), pred], 1)
    lam = np.diag([prior, prior * var])
    rhs = A.T @ truth + lam @ np.array([0.0, 1.0])
    a, k = np.linalg.solve(A.T @ A + lam, rhs)
    return float(a), float(k)


def loo_affine_residuals(pred: np.ndarray, truth: np.ndarray, prior: float) -> np.ndarray:
    """Leave-one-out residuals of :func:`fit_affine` (what a new frame's error looks like)."""
    n = len(pred)
    out = np.empty(n)
    for i in range(n):
        m = np.arange(n) != i
        a, k = fit_affine(pred[m], truth[m], prior)
        out[i] = truth[i] - (a + k * pred[i])
    return out


def fit_sides(pred: np.ndarray, truth: np.ndarray, prior: float = 1.0, min_side: int = 3) -> dict | None:
    """Two offsets, below and above a split of the readings, for one joint (rad).

    The split is taken between two neighbouring readings ``x0 < x1`` of ``pred`` [N], with at
    least ``min_side`` readings each side; each side's offset is the median of ``truth − pred``
    there, shrunk by ``n / (n + prior)``; of the splits the one with the least absolute error
    wins. Returns ``{"x": [x0, x1], "y": [x0 + below, x1 + above], "below", "above"}`` (a
    two-knot value map: readings below ``x0`` move by ``below``, above ``x1`` by ``above``,
    linearly between), or None where no split exists (fewer than ``2·min_side`` distinct
    readings, or every split would fold the map).
    """
    pred = np.asarray(pred, float)
    truth = np.asarray(truth, float)
    order = np.argsort(pred, kind="stable")
    x, r = pred[order], (truth - pred)[order]
    n = len(x)
    best = None
    for i in range(max(min_side, 1) - 1, n - max(min_side, 1)):
        x0, x1 = float(x[i]), float(x[i + 1])
        if x1 - x0 <= 1e-9:
            continue
        lo, hi = r[: i + 1], r[i + 1 :]
        below = float(np.median(lo)) * lo.size / (lo.size + prior)
        above = float(np.median(hi)) * hi.size / (hi.size + prior)
        if x1 + above < x0 + below:  # the map would fold: readings would swap order
            continue
        err = float(np.abs(np.where(pred < x1, pred + below, pred + above) - truth).sum())
        if best is None or err < best[0]:
            best = (err, {"x": [x0, x1], "y": [x0 + below, x1 + above], "below": below, "above": above})
    return None if best is None else best[1]


def fit_offset(pred: np.ndarray, truth: np.ndarray, prior: float = 1.0) -> dict:
    """One offset for the whole joint (rad), as a :func:`fit_sides` result: the median of
    ``truth − pred`` shrunk by ``n / (n + prior)`` (where no split has enough frames a side)."""
    pred = np.asarray(pred, float)
    r = np.asarray(truth, float) - pred
    off = float(np.median(r)) * r.size / (r.size + prior)
    x0 = float(pred.min())
    x1 = max(float(pred.max()), x0 + 1.0)
    return {"x": [x0, x1], "y": [x0 + off, x1 + off], "below": off, "above": off}


def apply_sides(pred: np.ndarray, fit: dict) -> np.ndarray:
    """Readings [N] (rad) through a :func:`fit_sides` result."""
    return apply_value_map(np.asarray(pred, float), np.asarray(fit["x"], float), np.asarray(fit["y"], float))


def loo_sides_residuals(pred: np.ndarray, truth: np.ndarray, prior: float = 1.0, min_side: int = 3) -> np.ndarray:
    """Leave-one-out residuals of :func:`fit_sides` (:func:`fit_offset` where no split exists)."""
    pred = np.asarray(pred, float)
    truth = np.asarray(truth, float)
    out = np.empty(len(pred))
    for i in range(len(pred)):
        m = np.arange(len(pred)) != i
        fit = fit_sides(pred[m], truth[m], prior, min_side) or fit_offset(pred[m], truth[m], prior)
        out[i] = truth[i] - apply_sides(pred[i : i + 1], fit)[0]
    return out
