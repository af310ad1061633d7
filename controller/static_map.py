"""Online estimate of a joint's static map ``q = offset + gain · u`` from the camera.

Why: the feed-forward puts the joint where the model says a command puts it. An offset or gain
error (a tendon that settled, a spool that slipped, no calibration at all) makes every large move
land ``offset + (gain − 1)·u`` off, and the integrator then spends a settling time removing it —
and, worse, overshoots on the way when the error grows with the move. The integrator's content
*is* a measurement of the static map at the present command, so the loop fits the map from
quasi-static frames (the reference model at rest, the command steady): pairs of command ``u``
(rad) and the sensor's raw reading ``z`` (rad, with its σ — not the filter's estimate, which leans
on this very model). The next move is then feed-forward-exact; the law moves the correction out of
its integrator into the map without changing the command (``JointLaw.set_map``).

The fit is Bayesian least squares with forgetting: a prior (the plant's offset and gain, σ
``prior_sigma``) plus the data, older samples down-weighted by ``forget`` per sample. Each frame's
weight is ``1/(σ² + bias²)/correlated``: consecutive frames of a resting joint share most of the
network's error (the same image), so they do not count as independent samples.
"""

from __future__ import annotations

import math

import numpy as np


class StaticMapEstimator:
    """Fits ``z = offset + gain · u`` (rad) online.

    Args:
        offset0, gain0: the prior (from the plant: nominal or calibrated).
        prior_sigma: (σ offset rad, σ gain) of the prior.
        forget: per-sample forgetting factor of the data (0 < forget ≤ 1).
        bias: σ (rad) added to each reading's σ: the part of the sensor error that frames share.
        correlated: how many consecutive resting frames count as one independent sample.
        gain_range: the fitted gain is clamped to this range (a sanity bound, not a tuning knob).
    """

    def __init__(self, offset0: float = 0.0, gain0: float = 1.0, *, prior_sigma=(0.5, 0.15), forget: float = 0.995,
                 bias: float = 0.03, correlated: float = 10.0, gain_range=(0.6, 1.6)) -> None:
        self.theta0 = np.array([float(offset0), float(gain0)])
        self.L0 = np.diag([1.0 / prior_sigma[0] ** 2, 1.0 / prior_sigma[1] ** 2])
        self.D = np.zeros((2, 2))
        self.d = np.zeros(2)
        self.forget, self.bias, self.correlated = float(forget), float(bias), float(correlated)
        self.gain_range = gain_range
        self.n = 0

    def add(self, u: float, z: float, sigma: float) -> None:
        """One quasi-static sample: command ``u`` (rad), reading ``z`` (rad) with σ (rad)."""
        if not (math.isfinite(u) and math.isfinite(z) and math.isfinite(sigma) and sigma > 0):
            return
        w = 1.0 / (sigma * sigma + self.bias * self.bias) / self.correlated
        phi = np.array([1.0, u])
        self.D = self.forget * self.D + w * np.outer(phi, phi)
        self.d = self.forget * self.d + w * phi * z
        self.n += 1

    @property
    def estimate(self) -> tuple[float, float]:
        """(offset rad, gain): the posterior mean, gain clamped to ``gain_range``."""
        A = self.L0 + self.D
        b = self.L0 @ self.theta0 + self.d
        off, gain = np.linalg.solve(A, b)
        lo, hi = self.gain_range
        if not lo <= gain <= hi:  # refit the offset with the gain held at the bound
            gain = min(max(gain, lo), hi)
            off = (b[0] - A[0, 1] * gain) / A[0, 0]
        return float(off), float(gain)

    @property
    def sigma(self) -> tuple[float, float]:
        """Posterior σ of (offset rad, gain)."""
        C = np.linalg.inv(self.L0 + self.D)
        return float(math.sqrt(C[0, 0])), float(math.sqrt(C[1, 1]))
