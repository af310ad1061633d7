"""Error figures of a joint sensor: the paper's metrics, calibration of σ, histograms, k-fold splits.

All angles in rad. ``pred``, ``sigma`` and ``truth`` of one joint are arrays of shape ``[N]``;
of several joints ``[N, J]``. Shares (``lt_0.05``, ``gt_0.15``, ``cover_1s``, ``cover_2s``) are
fractions in 0…1 of the samples counted.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from rig.errors import I2JError

LT = 0.05  # rad: the paper's "good" threshold (≈ 40 % of its errors are below it)
GT = 0.15  # rad: the paper's "bad" threshold (≈ 10 % of its errors are above it)

METRIC_KEYS = ("mae", "mse", "max", "lt_0.05", "gt_0.15", "cover_1s", "cover_2s")


class MetricsError(I2JError, ValueError):
    """Arrays of the wrong shape or length handed to a metric."""

    exit_code = 2


def _vec(x, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 2 and 1 in a.shape:  # a column or a row of one joint
        a = a.reshape(-1)
    if a.ndim != 1:
        raise MetricsError(f"{what} must be one value per sample (shape [N]), not shape {a.shape}")
    return a


def joint_metrics(pred, sigma, truth) -> dict[str, float]:
    """The paper's error figures of one joint, and the calibration of its σ.

    ``pred``, ``truth``: rad, shape ``[N]``; ``sigma``: rad, shape ``[N]``, or None where the
    model gives none. Samples whose prediction or truth is not finite are left out (their number
    is ``"dropped"``). Returns ``mae`` (rad), ``mse`` (rad²), ``max`` (rad, largest |error|),
    ``lt_0.05`` and ``gt_0.15`` (shares of |error| < 0.05 rad and > 0.15 rad), ``cover_1s`` and
    ``cover_2s`` (shares of |error| ≤ 1σ and ≤ 2σ among the samples with a finite σ; NaN without
    σ), and also ``rmse``, ``median`` (of |error|), ``p90``, ``bias`` (mean of pred − truth),
    ``sigma_median`` (rad), ``count``, ``dropped``. With no sample left every figure is NaN.
    """
    p = _vec(pred, "pred")
    t = _vec(truth, "truth")
    if p.shape != t.shape:
        raise MetricsError(f"pred has {p.size} values but truth {t.size}; they must be the same samples")
    s = None
    if sigma is not None:
        s = _vec(sigma, "sigma")
        if s.shape != p.shape:
            raise MetricsError(f"sigma has {s.size} values but pred {p.size}; give one σ per prediction or None")
    ok = np.isfinite(p) & np.isfinite(t)
    n = int(ok.sum())
    nan = float("nan")
    out: dict[str, float] = {k: nan for k in METRIC_KEYS}
    out.update(rmse=nan, median=nan, p90=nan, bias=nan, sigma_median=nan, count=n, dropped=int(p.size - n))
    if n == 0:
        return out
    e = p[ok] - t[ok]
    a = np.abs(e)
    out.update(
        mae=float(a.mean()),
        mse=float((e * e).mean()),
        max=float(a.max()),
        **{"lt_0.05": float((a < LT).mean()), "gt_0.15": float((a > GT).mean())},
        rmse=float(math.sqrt((e * e).mean())),
        median=float(np.median(a)),
        p90=float(np.percentile(a, 90)),
        bias=float(e.mean()),
    )
    if s is not None:
        ss = s[ok]
        fin = np.isfinite(ss)
        if fin.any():
            out["cover_1s"] = float((a[fin] <= ss[fin]).mean())
            out["cover_2s"] = float((a[fin] <= 2 * ss[fin]).mean())
            out["sigma_median"] = float(np.median(ss[fin]))
    return out


def per_joint(pred, sigma, truth, joints: Sequence[str]) -> dict[str, dict[str, float]]:
    """:func:`joint_metrics` for each column of ``[N, J]`` arrays, keyed by joint name."""
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    if p.ndim == 1:
        p, t = p[:, None], t[:, None]
    s = None if sigma is None else np.asarray(sigma, dtype=np.float64).reshape(p.shape)
    if p.shape != t.shape or p.shape[1] != len(joints):
        raise MetricsError(
            f"pred {p.shape} and truth {t.shape} must both be [N, {len(joints)}] for joints {list(joints)}"
        )
    return {j: joint_metrics(p[:, i], None if s is None else s[:, i], t[:, i]) for i, j in enumerate(joints)}


def overall(pred, sigma, truth) -> dict[str, float]:
    """:func:`joint_metrics` over every joint's errors pooled (the paper has one joint; we may have more)."""
    p = np.asarray(pred, dtype=np.float64).reshape(-1)
    s = None if sigma is None else np.asarray(sigma, dtype=np.float64).reshape(-1)
    return joint_metrics(p, s, np.asarray(truth, dtype=np.float64).reshape(-1))


def coverage_curve(err, sigma, ks: Sequence[float] = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)) -> list[dict[str, float]]:
    """Share of |error| ≤ k·σ for each k, beside what a Gaussian of that σ would hold.

    A calibrated σ puts the measured share near the expected one (68 % at 1σ, 95 % at 2σ);
    below it the sensor is overconfident.
    """
    a = np.abs(_vec(err, "err"))
    s = _vec(sigma, "sigma")
    ok = np.isfinite(a) & np.isfinite(s)
    a, s = a[ok], s[ok]
    out = []
    for k in ks:
        measured = float((a <= k * s).mean()) if a.size else float("nan")
        out.append({"k": float(k), "measured": measured, "gaussian": math.erf(k / math.sqrt(2))})
    return out


def error_histogram(err, bins: int | Sequence[float] = 40, *, absolute: bool = False,
                    limit: float | None = None) -> dict[str, list[float]]:
    """Histogram data of errors (rad): ``{"edges": [B+1], "counts": [B], "share": [B]}``.

    ``absolute`` bins |error| from 0; otherwise signed errors symmetric around 0. ``limit``
    (rad) bounds the range (default: the largest |error|, at least 0.2 rad, so the paper's
    thresholds show); errors beyond it fall in the outermost bins.
    """
    e = _vec(err, "err")
    e = e[np.isfinite(e)]
    if absolute:
        e = np.abs(e)
    lim = limit if limit is not None else max(0.2, float(np.abs(e).max()) if e.size else 0.2)
    if isinstance(bins, int):
        edges = np.linspace(0.0 if absolute else -lim, lim, bins + 1)
    else:
        edges = np.asarray(bins, dtype=np.float64)
    clipped = np.clip(e, edges[0], edges[-1])
    counts, _ = np.histogram(clipped, edges)
    total = max(int(counts.sum()), 1)
    return {"edges": edges.tolist(), "counts": counts.astype(int).tolist(), "share": (counts / total).tolist()}


def kfold_indices(n: int, k: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """k-fold split of ``range(n)`` without shuffling: ``k`` contiguous test folds in order.

    As scikit-learn's ``KFold(shuffle=False)`` (what the paper's Keras code used): the first
    ``n % k`` folds hold ``n // k + 1`` samples, the others ``n // k``. Returns ``[(train, test)]``
    of int64 index arrays; the test folds are disjoint and cover ``range(n)``.
    """
    if not isinstance(n, (int, np.integer)) or not isinstance(k, (int, np.integer)):
        raise MetricsError(f"kfold needs integers, not n={n!r}, k={k!r}")
    if k < 2:
        raise MetricsError(f"k-fold needs k ≥ 2 folds, not {k}")
    if n < k:
        raise MetricsError(f"{n} samples cannot make {k} folds; use at most {n} folds or more samples")
    sizes = np.full(k, n // k, dtype=np.int64)
    sizes[: n % k] += 1
    stops = np.cumsum(sizes)
    starts = stops - sizes
    idx = np.arange(n, dtype=np.int64)
    return [(np.concatenate([idx[:a], idx[b:]]), idx[a:b]) for a, b in zip(starts, stops)]
