"""χ² quantiles against scipy, and NIS / NEES inside their 95 % bounds on streams whose truth
follows the filter's own model (so a correct filter must be consistent)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.stats import chi2

from conftest import untuned_filter
from estimation import JointFilter, ServoModel
from estimation.consistency import chi2_cdf, chi2_ppf, mean_bounds, nees, nis, summary


@dataclass
class Reading:
    t: float
    q: dict
    sigma: dict


@pytest.mark.parametrize("p,dof", [(0.99, 1), (0.95, 1), (0.025, 2000), (0.975, 2000), (0.5, 3), (0.001, 7)])
def test_chi2_quantile_matches_scipy(p, dof):
    assert chi2_ppf(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-9)
    assert chi2_cdf(chi2.ppf(p, dof), dof) == pytest.approx(p, abs=1e-10)


def test_mean_bounds_and_nis_nees_helpers():
    lo, hi = mean_bounds(500, 1, 0.95)
    assert lo == pytest.approx(chi2.ppf(0.025, 500) / 500) and hi == pytest.approx(chi2.ppf(0.975, 500) / 500)
    assert nis([0.2, -0.1], [0.04, 0.01]).tolist() == pytest.approx([1.0, 1.0])
    e = np.array([[1.0, 0.0], [0.0, 2.0]])
    P = np.array([np.eye(2), 4 * np.eye(2)])
    assert nees(e, P).tolist() == pytest.approx([1.0, 1.0])
    s = summary(np.random.default_rng(0).chisquare(1, 3000))
    assert s["inside"] and s["n"] == 3000


def _consistency_run(commanded: bool, seed: int, n: int = 2500, nees_at=(), bias: float = 0.0):
    rng = np.random.default_rng(seed)
    walk, dt, bias_tau = 0.1, 1 / 30, 1.0
    m = ServoModel(tau=0.08, max_speed=3.0)
    kw = dict(sigma0=1.0, rate_sigma0=0.0, accel=0.0, free_accel=0.0, walk=walk, model_error=0.0, bias_sigma=bias,
              bias_tau=bias_tau, gate=1 - 1e-9)
    f = untuned_filter(["a"], {"a": {"tau": m.tau, "max_speed": m.max_speed}}, **kw)
    q, u = float(rng.normal()), 0.0  # truth drawn from the filter's prior N(0, 1)
    b, psi = bias * float(rng.normal()), math.exp(-dt / bias_tau)  # the sensor's persistent error
    nis_v, nees_v = [], []
    for k in range(n):
        t = k * dt
        # u: the goal sent at the previous frame, in force since (the controller's loop)
        f.predict(t, {"a": u} if commanded else None)
        sig = float(rng.uniform(0.02, 0.2))
        f.update(Reading(t=t, q={"a": q + b + rng.normal() * sig}, sigma={"a": sig}))
        nis_v.append(f.last_nis["a"])
        if k in nees_at:
            nees_v.append((f.state[0]["a"] - q) ** 2 / f.sigma["a"] ** 2)
        if commanded and k % 45 == 0:
            u = float(rng.uniform(-2, 2))  # sent now, at t
        # truth moves to the next frame by the same model the filter assumes
        if commanded:
            q, _ = m.propagate(q, m.target(u), dt)
        q += rng.normal() * walk * math.sqrt(dt)
        b = psi * b + bias * math.sqrt(1 - psi * psi) * rng.normal()
    return nis_v, nees_v


@pytest.mark.parametrize("commanded,bias", [(False, 0.0), (True, 0.0), (True, 0.05)])
def test_nis_inside_its_95_percent_bounds(commanded, bias):
    # Innovations of a consistent filter are white: the time average of one run is a valid test.
    # With bias > 0 the readings carry a persistent (Gauss–Markov) error the filter models.
    nis_v, _ = _consistency_run(commanded, seed=11, bias=bias)
    s = summary(nis_v)
    assert s["inside"], s


def test_nees_inside_its_95_percent_bounds_over_independent_runs():
    # Successive estimates are correlated, so NEES is averaged over independent runs instead.
    vals = []
    for seed in range(300):
        vals += _consistency_run(True, seed=1000 + seed, n=50, nees_at=(10, 49))[1]
    s = summary(vals[0::2])
    assert s["inside"], s
    s = summary(vals[1::2])
    assert s["inside"], s


def test_an_overconfident_sensor_shows_up_in_the_nis():
    # The same stream with σ reported 3× too small: the NIS mean must leave its bounds.
    rng = np.random.default_rng(4)
    f = untuned_filter(["a"], sigma0=1.0, rate_sigma0=0.0, free_accel=0.0, walk=0.02, bias_sigma=0.0, gate=1 - 1e-9)
    vals = []
    for k in range(1000):
        f.update(Reading(t=k / 30, q={"a": rng.normal() * 0.1}, sigma={"a": 0.1 / 3}))
        vals.append(f.last_nis["a"])
    s = summary(vals[50:])
    assert not s["inside"] and s["mean"] > s["hi"]
