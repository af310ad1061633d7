"""The joint filter's equations through ``filterpy.kalman.KalmanFilter``: the cross-check of the
fast engine (``JointFilter(engine="filterpy")``; ``tests/test_estimation_filter.py`` checks the
two agree). Off the hot path: the fast engine never imports it.

One 3-state ``KalmanFilter`` per joint; each call loads the joint's state list (layout in
``estimation.joint_state``), runs filterpy's predict or update on it and stores the result back.
"""

from __future__ import annotations

import numpy as np

from estimation.joint_state import _B, _D, _P00, _P01, _P02, _P11, _P12, _P22, _Q


class FilterpyEngine:
    """``predict`` / ``update`` of ``n`` joints' states through filterpy (rad, s)."""

    def __init__(self, n: int) -> None:
        from filterpy.kalman import KalmanFilter

        self._kf = [KalmanFilter(dim_x=3, dim_z=1) for _ in range(n)]
        for kf in self._kf:
            kf.H = np.array([[1.0, 0.0, 1.0]])  # z = q + b

    def _load(self, i: int, s: list):
        kf = self._kf[i]
        kf.x = np.array([[s[_Q]], [s[_D]], [s[_B]]])
        kf.P = np.array([[s[_P00], s[_P01], s[_P02]], [s[_P01], s[_P11], s[_P12]], [s[_P02], s[_P12], s[_P22]]])
        return kf

    @staticmethod
    def _store(s: list, kf) -> None:
        x, P = kf.x, kf.P
        s[_Q], s[_D], s[_B] = float(x[0, 0]), float(x[1, 0]), float(x[2, 0])
        s[_P00], s[_P01], s[_P02] = float(P[0, 0]), float(P[0, 1]), float(P[0, 2])
        s[_P11], s[_P12], s[_P22] = float(P[1, 1]), float(P[1, 2]), float(P[2, 2])

    def predict(self, i: int, s: list, qn: float, E: float, dt: float, phi: float, psi: float,
                q00: float, q01: float, q11: float, q22: float) -> None:
        """One prediction step of joint ``i`` over ``dt`` s: the model's propagated angle ``qn``,
        its slope ``E``, the decays ``phi`` (d) and ``psi`` (b), and the process noise ``q··``."""
        kf = self._load(i, s)
        F = np.array([[E, dt, 0.0], [0.0, phi, 0.0], [0.0, 0.0, psi]])
        # The model's nonlinear part enters as a control term: F x + B·1 = [qn + dt·d, phi·d, psi·b].
        B = np.array([[qn - E * s[_Q]], [0.0], [0.0]])
        Q = np.array([[q00, q01, 0.0], [q01, q11, 0.0], [0.0, 0.0, q22]])
        kf.predict(u=np.array([[1.0]]), B=B, F=F, Q=Q)
        self._store(s, kf)

    def update(self, i: int, s: list, z: float, r: float) -> None:
        """Take reading ``z`` (rad) of variance ``r`` (rad²) into joint ``i``'s state."""
        kf = self._load(i, s)
        kf.update(np.array([[z]]), R=np.array([[r]]))
        self._store(s, kf)
