"""Offline smoothing (Rauch–Tung–Striebel) of a joint stream, for replay and calibration.

The forward pass is :class:`estimation.joint_filter.JointFilter` itself (same model, gating and
noise); the backward pass uses the priors the filter stored, so the commanded motion (a control
input filterpy's ``rts_smoother`` has no place for) is handled exactly::

    C_k   = P_k F_{k+1}ᵀ (P⁻_{k+1})⁻¹
    x̃_k   = x_k + C_k (x̃_{k+1} − x⁻_{k+1})
    P̃_k   = P_k + C_k (P̃_{k+1} − P⁻_{k+1}) C_kᵀ

Without a control input this is ``filterpy.kalman.rts_smoother`` (tests check they agree).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from estimation.errors import EstimationError
from estimation.joint_filter import _B, _D, _P00, _P01, _P02, _P11, _P12, _P22, _Q, JointFilter


def rts_smooth(xs, Ps, x_priors, P_priors, Fs) -> tuple[np.ndarray, np.ndarray]:
    """RTS backward pass over a filtered sequence.

    ``xs`` [N, n] and ``Ps`` [N, n, n]: the filter's posteriors; ``x_priors`` [N, n],
    ``P_priors`` [N, n, n] and ``Fs`` [N, n, n]: the prediction *into* step k (index 0 unused).
    Returns the smoothed means [N, n] and covariances [N, n, n].
    """
    xs = np.asarray(xs, dtype=float)
    Ps = np.asarray(Ps, dtype=float)
    xp = np.asarray(x_priors, dtype=float)
    Pp = np.asarray(P_priors, dtype=float)
    Fs = np.asarray(Fs, dtype=float)
    n = len(xs)
    if not (len(Ps) == len(xp) == len(Pp) == len(Fs) == n):
        raise EstimationError(
            f"rts_smooth: sequences differ in length (x {len(xs)}, P {len(Ps)}, priors {len(xp)}/{len(Pp)}, F {len(Fs)})")
    x, P = xs.copy(), Ps.copy()
    for k in range(n - 2, -1, -1):
        C = Ps[k] @ Fs[k + 1].T @ np.linalg.inv(Pp[k + 1])
        x[k] = xs[k] + C @ (x[k + 1] - xp[k + 1])
        P[k] = Ps[k] + C @ (P[k + 1] - Pp[k + 1]) @ C.T
    return x, P


@dataclass
class Smoothed:
    """Per joint name: ``t`` [N] s (the readings' image times), smoothed ``q`` [N] rad,
    ``q_dot`` [N] rad/s and ``sigma`` [N] rad, and the forward filter's ``q_filtered`` and
    ``sigma_filtered`` [N] for comparison; ``accepted`` [N] bool per joint."""

    t: np.ndarray
    q: dict
    q_dot: dict
    sigma: dict
    q_filtered: dict
    sigma_filtered: dict
    accepted: dict
    stats: dict


def smooth(joints: Iterable[str], measurements, commands: Iterable = (), params: dict | None = None,
           **filter_kw) -> Smoothed:
    """Smooth a whole recorded stream offline.

    ``measurements``: objects with ``.t``, ``.q``, ``.sigma`` (as for ``JointFilter.update``), in
    any order (sorted by image time here). ``commands``: ``(t, {joint: goal rad})`` pairs, the
    goals sent at time t. ``params`` and ``filter_kw`` go to :class:`JointFilter`.
    """
    joints = list(joints)
    ms = sorted(measurements, key=lambda m: float(m.t))
    if not ms:
        raise EstimationError("smooth: no measurements to smooth")
    filter_kw.setdefault("history", 0.0)
    f = JointFilter(joints, params, **filter_kw)
    for tc, u in sorted(commands, key=lambda c: float(c[0])):
        f.command(tc, u)
    J, N = len(joints), len(ms)
    xs = np.zeros((J, N, 3)); Ps = np.zeros((J, N, 3, 3))
    xp = np.zeros((J, N, 3)); Pp = np.zeros((J, N, 3, 3)); Fs = np.zeros((J, N, 3, 3))
    targets = np.full((J, N), np.nan)
    acc = np.zeros((J, N), dtype=bool)
    ts = np.zeros(N)

    def grab(x, P, k):
        for j, s in enumerate(f._s):  # the filter's flat state list, read by its own indices
            x[j, k] = (s[_Q], s[_D], s[_B])
            P[j, k] = ((s[_P00], s[_P01], s[_P02]), (s[_P01], s[_P11], s[_P12]), (s[_P02], s[_P12], s[_P22]))

    for k, m in enumerate(ms):
        f._trace = [[1.0, 0.0, 1.0, 1.0] for _ in joints]
        f.predict(float(m.t))
        for j, tr in enumerate(f._trace):
            Fs[j, k] = ((tr[0], tr[1], 0.0), (0.0, tr[2], 0.0), (0.0, 0.0, tr[3]))
        f._trace = None
        grab(xp, Pp, k)
        f.update(m)
        grab(xs, Ps, k)
        ts[k] = f.time
        for j, n in enumerate(joints):
            acc[j, k] = f.last_decision.get(n) in ("accepted", "reset")
            tg = f._target_at(j, f.time)
            targets[j, k] = math.nan if tg is None else tg
    out = dict(q={}, q_dot={}, sigma={}, q_filtered={}, sigma_filtered={}, accepted={})
    for j, n in enumerate(joints):
        x, P = rts_smooth(xs[j], Ps[j], xp[j], Pp[j], Fs[j])
        model = f.models[j]
        rate = np.array([0.0 if math.isnan(tg) else model.rate(q, tg)[0] for q, tg in zip(x[:, 0], targets[j])])
        out["q"][n] = x[:, 0]
        out["q_dot"][n] = rate + x[:, 1]
        out["sigma"][n] = np.sqrt(P[:, 0, 0])
        out["q_filtered"][n] = xs[j, :, 0]
        out["sigma_filtered"][n] = np.sqrt(Ps[j, :, 0, 0])
        out["accepted"][n] = acc[j]
    return Smoothed(t=ts, stats=f.stats, **out)
