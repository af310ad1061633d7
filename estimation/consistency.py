"""Consistency of an estimator, measured rather than assumed: NIS, NEES and their χ² bounds.

A consistent Kalman filter's normalised innovation squared (NIS, ``y²/S`` per scalar reading)
is χ²-distributed with one degree of freedom; its normalised estimation error squared (NEES,
``eᵀ P⁻¹ e`` against known truth) with ``dim x`` degrees of freedom. The mean of ``n``
independent values then lies inside ``chi2_ppf((1∓p)/2, n·dof) / n`` with probability ``p``.

The χ² quantile is computed here (regularised incomplete gamma function and bisection) so that
``estimation/`` needs numpy and filterpy only; ``tests/test_estimation_consistency.py`` checks
it against scipy.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from estimation.errors import EstimationError


def _gamma_p(a: float, x: float) -> float:
    """Regularised lower incomplete gamma P(a, x) (series below a+1, continued fraction above)."""
    if x <= 0.0:
        return 0.0
    gln = math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        ap = a
        for _ in range(100_000):
            ap += 1.0
            term *= x / ap
            total += term
            if abs(term) < abs(total) * 1e-15:
                break
        return total * math.exp(-x + a * math.log(x) - gln)
    # Modified Lentz continued fraction for Q(a, x).
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 100_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return 1.0 - math.exp(-x + a * math.log(x) - gln) * h


def chi2_cdf(x: float, dof: float) -> float:
    """P(X ≤ x) for X ~ χ²(dof)."""
    if dof <= 0:
        raise EstimationError(f"χ² degrees of freedom must be > 0, got {dof}")
    return _gamma_p(dof / 2.0, x / 2.0)


@lru_cache(maxsize=256)
def chi2_ppf(p: float, dof: float) -> float:
    """The χ²(dof) quantile: the x with ``chi2_cdf(x, dof) = p`` (0 < p < 1)."""
    if not 0.0 < p < 1.0:
        raise EstimationError(f"χ² quantile needs 0 < p < 1, got {p}")
    if dof <= 0:
        raise EstimationError(f"χ² degrees of freedom must be > 0, got {dof}")
    lo, hi = 0.0, max(10.0, dof)
    while chi2_cdf(hi, dof) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dof) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def mean_bounds(n: int, dof: int = 1, p: float = 0.95) -> tuple[float, float]:
    """Two-sided ``p`` interval of the mean of ``n`` independent χ²(dof) values.

    For the NIS of ``n`` scalar readings use ``dof = 1``; for the NEES of an ``m``-state
    estimate use ``dof = m``.
    """
    if n < 1:
        raise EstimationError(f"need at least one sample for χ² bounds, got n = {n}")
    k = n * dof
    return chi2_ppf((1.0 - p) / 2.0, k) / n, chi2_ppf((1.0 + p) / 2.0, k) / n


def nis(innovation, S) -> np.ndarray:
    """Normalised innovation squared ``y² / S`` per scalar reading.

    ``innovation`` [N] rad (reading − predicted), ``S`` [N] rad² (innovation variance).
    """
    y = np.asarray(innovation, dtype=float)
    s = np.asarray(S, dtype=float)
    if y.shape != s.shape:
        raise EstimationError(f"innovations {y.shape} and variances {s.shape} differ in shape")
    if np.any(s <= 0):
        raise EstimationError("innovation variances must be > 0")
    return y * y / s


def nees(errors, P) -> np.ndarray:
    """Normalised estimation error squared ``eᵀ P⁻¹ e`` per step.

    ``errors`` [N, n] (estimate − truth; or [N] for a scalar state), ``P`` [N, n, n] (or [N]).
    """
    e = np.asarray(errors, dtype=float)
    p = np.asarray(P, dtype=float)
    if e.ndim == 1:
        if p.shape != e.shape:
            raise EstimationError(f"errors {e.shape} and variances {p.shape} differ in shape")
        return e * e / p
    if p.shape != e.shape + e.shape[-1:]:
        raise EstimationError(f"errors {e.shape} need covariances [N, n, n], got {p.shape}")
    return np.einsum("ni,ni->n", e, np.linalg.solve(p, e[..., None])[..., 0])


def summary(values, dof: int = 1, p: float = 0.95) -> dict:
    """Mean of NIS/NEES values, its ``p`` bounds, and whether it lies inside them."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise EstimationError("no finite NIS/NEES values to summarise")
    lo, hi = mean_bounds(int(v.size), dof, p)
    m = float(v.mean())
    return {"n": int(v.size), "mean": m, "lo": lo, "hi": hi, "inside": bool(lo <= m <= hi), "dof": dof}
