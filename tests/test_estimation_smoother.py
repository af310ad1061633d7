"""RTS smoothing: filterpy's equations without a control input, and less error than the filter
on a commanded stream with known truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter, rts_smoother

from conftest import UNTUNED
from estimation import ServoModel
from estimation.smoother import rts_smooth, smooth


@dataclass
class Reading:
    t: float
    q: dict
    sigma: dict


def test_rts_smooth_equals_filterpys_without_control():
    rng = np.random.default_rng(0)
    dt = 0.1
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F = np.array([[1.0, dt], [0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.Q = np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]) * 0.5
    kf.R = np.array([[0.04]])
    kf.P = np.eye(2)
    zs = [np.array([[0.3 * k * dt + rng.normal() * 0.2]]) for k in range(60)]
    xs, Ps, xp, Pp = kf.batch_filter(zs)
    x_ref, P_ref, _, _ = rts_smoother(xs, Ps, [kf.F] * 60, [kf.Q] * 60)
    x, P = rts_smooth(xs[:, :, 0], Ps, xp[:, :, 0], Pp, [kf.F] * 60)
    assert np.allclose(x, x_ref[:, :, 0], atol=1e-12)
    assert np.allclose(P, P_ref, atol=1e-12)


def test_smoothing_a_commanded_stream_beats_the_filter():
    rng = np.random.default_rng(3)
    m = ServoModel(tau=0.1, max_speed=3.0)
    dt, n = 1 / 30, 600
    q, u, truth, ms, cmds = 0.0, 0.0, [], [], []
    for k in range(n):
        t = k * dt
        if k % 50 == 0:
            u = float(rng.uniform(-2, 2))
            cmds.append((t, {"a": u}))
        truth.append(q)
        sig = float(rng.uniform(0.05, 0.3))
        if rng.random() > 0.1:  # 10 % dropped frames
            ms.append(Reading(t=t, q={"a": q + rng.normal() * sig}, sigma={"a": sig}))
        q, _ = m.propagate(q, m.target(u), dt)
        q += rng.normal() * 0.02 * np.sqrt(dt)
    truth = np.array(truth)
    r = smooth(["a"], reversed(ms), cmds, {"a": {"tau": m.tau, "max_speed": m.max_speed}}, **UNTUNED)
    idx = np.rint(r.t / dt).astype(int)
    e_f = r.q_filtered["a"] - truth[idx]
    e_s = r.q["a"] - truth[idx]
    rmse_f, rmse_s = np.sqrt(np.mean(e_f**2)), np.sqrt(np.mean(e_s**2))
    assert rmse_s < 0.8 * rmse_f, (rmse_s, rmse_f)
    assert np.all(r.sigma["a"] <= r.sigma_filtered["a"] + 1e-12)
    # The smoothed σ is honest: about 95 % of errors inside 2σ.
    assert 0.9 < np.mean(np.abs(e_s) < 2 * r.sigma["a"]) <= 1.0
    assert r.accepted["a"].mean() > 0.95 and len(r.t) == len(ms)
