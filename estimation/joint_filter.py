"""The joint filter: a joint estimate the controller can trust, from readings that are noisy,
late, ambiguous and sometimes wrong, and the commanded motion.

State, per joint (joints are independent blocks; one block is a 3-state Kalman filter)::

    x = [q, d, b]    q the joint angle (rad), d the unmodelled rate (rad/s),
                     b the sensor's slowly varying error (rad)

Process model, between events, with ``m`` the servo's commanded response
(:class:`estimation.servo_model.ServoModel`: first order, rate limited, dead time)::

    q̇ = m(q, u(t − dead_time)) + d        ḋ = −d / tau_d + w_d        ḃ = −b / bias_tau + w_b

``d`` absorbs what the servo model misses (a wrong time constant, backlash, a push). ``b`` is the
part of the sensor's error that persists from frame to frame (the same scene gives the same error;
an occlusion gives a steady wrong answer): a Gauss–Markov process of stationary σ ``bias_sigma``
and correlation time ``bias_tau``, so that many readings of a still arm do not make the filter
believe it knows the angle better than the sensor's persistent error allows (``bias_sigma = 0``
removes it: a 2-state filter). Before the filter has seen a command for a joint, ``m ≡ 0`` and
``d`` is the whole rate: a constant-velocity model. The model is integrated exactly and linearised
at the estimate (F = [[∂q'/∂q, dt, 0], [0, φ, 0], [0, 0, ψ]]);
the noise is filterpy's ``Q_continuous_white_noise`` on (q, d) with spectral density
``accel²`` (it composes when a step is split at a command change), plus a random walk on q
(``walk²·dt``) and a model error proportional to the commanded displacement
(``(model_error · Δq_model)²``): the faster the commanded motion, the less the model is trusted.

Measurement: ``z = q + b + v``, ``v ~ N(0, σ²)`` with σ the reading's own per-joint σ. A reading
whose normalised innovation ``y²/S`` exceeds the χ²(1) quantile ``gate`` is rejected and counted
(after two rejections in a row, the stricter ``gate_after_reject``); after ``reset_after`` s of uninterrupted rejections the joint's variance is inflated to the
innovation and the reading taken (the model, not the sensor, was wrong).

Time: every reading carries its *image* time. A reading older than the filter's time is applied
at its image time: the filter restores the snapshot before it from a ``history`` s window and
replays the later predictions and readings (commands are kept in a time-stamped log), so a late
reading gives the same estimate as the same readings in order.

Engines: ``"fast"`` (default) runs the same equations on Python floats (the hot path, a few µs
per joint); ``"filterpy"`` runs them through ``filterpy.kalman.KalmanFilter`` for validation
(``estimation.filterpy_engine``). ``tests/test_estimation_filter.py`` checks they agree.

Defaults: the settings the servo loop runs (``controller.servo_loop.build_loop``), measured there:

- ``tau_d`` 0.2 s ties the unmodelled rate back hard (``inf`` would make d a random walk): the
  sensor's errors are correlated over neighbouring frames (the same pose, the same slack), so in
  the loop a free d learns a rate from them and runs the estimate ahead of a move (measured on the
  shipped sim model: an estimate 1.2 rad ahead, then stale).
- ``accel`` 3.0 rad/s^1.5: the nominal plant of an uncalibrated servo runs ahead of the real one
  during a move, and with a sharp sensor (σ 0.01 rad) a smaller accel leaves the estimate on the
  plant's side of the readings (a truth-reading stand-in: final errors up to 0.06 rad at accel 1,
  0.02 at 3).
- ``reset_after`` 0.1 s (3 frames), well below the loop watchdog's ``stale_after`` (0.3 s):
  readings rejected for 3 frames in a row that agree with each other mean the model is wrong, not
  the sensor; with 1.5 s the watchdog stopped the loop first whenever the gate locked out a sharp
  sensor.
- ``wide_sigma`` :data:`BLIND_SIGMA` (0.2 rad) / ``wide_inflation`` 30: a slack reading
  (σ ≈ 0.4 rad) counts as one in 30 frames, its error being the pose's (docs/estimation.md).

The figures behind these choices are in docs/controller.md and docs/estimation.md; offline
benches that study the filter alone (``controller.bench_filter``) pass their own settings.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections import deque
from typing import Iterable

import numpy as np

from estimation.consistency import chi2_ppf
from estimation.errors import EstimationError
from estimation.servo_model import ServoModel

from estimation.joint_state import _B, _D, _P00, _P01, _P02, _P11, _P12, _P22, _Q, _RUN0, _RUNN, _TACC

#: σ (rad) of a reading above which the picture cannot tell the joint (tendon slack): the camera
#: is blind there. The default of ``JointFilter(wide_sigma=)``; a sensor may carry its own
#: (``blind_sigma``), which the loop passes (``controller.blind``).
BLIND_SIGMA = 0.2

ACCEPTED, REJECTED, RESET, NO_INFO = "accepted", "rejected", "reset", "no-info"


def _num(x, what: str) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        raise EstimationError(f"{what} = {x!r} is not a number") from None


def _check_settings(values: dict, *, gate: float, gate_after_reject: float, engine: str) -> None:
    """Raise ``EstimationError`` naming the first of ``JointFilter``'s settings out of its range."""
    for k, v in values.items():
        v = _num(v, k)
        if math.isnan(v) or v < 0 or (k in ("sigma0", "tau_d", "bias_tau", "wide_sigma") and v <= 0) or (
                math.isinf(v) and k not in ("tau_d", "wide_sigma")) or (k == "wide_inflation" and v < 1):
            raise EstimationError(f"JointFilter: {k} = {v!r} must be a number "
                                  + ("> 0 (inf allowed)" if k in ("tau_d", "wide_sigma") else
                                     "≥ 1, finite" if k == "wide_inflation" else
                                     "> 0, finite" if k in ("sigma0", "bias_tau") else "≥ 0, finite"))
    for k, v in (("gate", gate), ("gate_after_reject", gate_after_reject)):
        if not 0.0 < v < 1.0:
            raise EstimationError(f"JointFilter: {k} = {v} is a probability, 0 < {k} < 1")
    if engine not in ("fast", "filterpy"):
        raise EstimationError(f"JointFilter: engine {engine!r}; use 'fast' or 'filterpy'")


class JointFilter:
    """Kalman filter over named joints, driven by commands and the sensor's readings.

    Parameters
    ----------
    joints : names of the joints (order kept in the outputs).
    params : optional ``{joint: {tau, dead_time, max_speed, offset, gain, backlash, deadband}}``
        per-joint servo model (s, rad/s, rad; a calibration's output); missing keys and missing
        joints take :data:`estimation.servo_model.DEFAULTS`.
    q0 : optional ``{joint: rad}`` initial angles; otherwise the first reading sets them
        (the prior σ is ``sigma0``).
    sigma0 : prior σ of q (rad). rate_sigma0 : prior σ of d (rad/s).
    gate : probability of the χ²(1) gate (0.99 rejects ~1 % of consistent readings).
    gate_after_reject : the stricter gate for a reading that follows two or more rejected ones
        of its joint (an occlusion's wrong answers must not slip in as the arm moves through
        them; a reading that agrees well is taken at once).
    accel : spectral density root of d's white noise while commanded (rad/s^1.5).
    free_accel : the same before any command (constant-velocity mode), rad/s^1.5.
    walk : random walk of q (rad/√s). model_error : relative error of the commanded displacement.
    bias_sigma : stationary σ of the sensor's persistent error b (rad); 0 disables it.
    bias_tau : its correlation time (s).
    tau_d : correlation time of the unmodelled rate d (s); ``inf`` makes d a random walk, so the
        angle's σ keeps growing while readings are missing.
    history : how far back (s) a late reading can still be applied at its image time.
    reset_after : rejections lasting this long (s) make the filter trust the sensor again.
    init_sigma : the σ (rad) a joint's first accepted reading leaves at least: one reading is not
        yet confirmed, and an outlier at start must not lock the good readings out.
    wide_sigma, wide_inflation : a reading whose σ exceeds ``wide_sigma`` (rad; inf: off)
        has its variance multiplied by ``wide_inflation`` (≥ 1). Such a reading says the picture
        cannot tell the joint (tendon slack): its error is that pose's, the same in every frame
        of it, so ``wide_inflation`` frames together count as one reading, and a still arm's
        stream of them does not drag the estimate to the zone's mean. It is still a reading: it
        keeps the estimate from going stale and is gated as any other.
    engine : ``"fast"`` or ``"filterpy"`` (same equations; see the module docstring).
    """

    def __init__(self, joints: Iterable[str], params: dict | None = None, *, q0: dict | None = None,
                 sigma0: float = 5.0, rate_sigma0: float = 1.0, gate: float = 0.99,
                 accel: float = 3.0, free_accel: float = 30.0, walk: float = 0.02,
                 model_error: float = 0.2, bias_sigma: float = 0.03, bias_tau: float = 2.0,
                 tau_d: float = 0.2, history: float = 1.0,
                 reset_after: float = 0.1, gate_after_reject: float = 0.9, init_sigma: float = 1.0,
                 wide_sigma: float = BLIND_SIGMA, wide_inflation: float = 30.0, engine: str = "fast"):
        self.joints: list[str] = list(joints)
        if not self.joints:
            raise EstimationError("JointFilter needs at least one joint name")
        if len(set(self.joints)) != len(self.joints):
            raise EstimationError(f"joint names repeat: {self.joints}")
        _check_settings(dict(sigma0=sigma0, rate_sigma0=rate_sigma0, accel=accel, free_accel=free_accel,
                             walk=walk, model_error=model_error, bias_sigma=bias_sigma, bias_tau=bias_tau,
                             tau_d=tau_d, history=history, reset_after=reset_after, init_sigma=init_sigma,
                             wide_sigma=wide_sigma, wide_inflation=wide_inflation),
                        gate=gate, gate_after_reject=gate_after_reject, engine=engine)
        self._index = {n: i for i, n in enumerate(self.joints)}
        params = params or {}
        unknown = sorted(set(params) - set(self.joints))
        if unknown:
            raise EstimationError(
                f"JointFilter: parameters for unknown joint(s) {unknown}; the joints are {self.joints}")
        self.models: list[ServoModel] = [
            ServoModel.from_dict(params.get(n), where=f"servo model of joint {n!r}") for n in self.joints]
        self.gate = float(gate)
        self.gate_nis = chi2_ppf(self.gate, 1)
        self.gate_after_reject = float(gate_after_reject)
        self.gate_nis_after_reject = chi2_ppf(min(self.gate, self.gate_after_reject), 1)
        self._qc = float(accel) ** 2
        self._qc_free = float(free_accel) ** 2
        self._walk2 = float(walk) ** 2
        self._kappa2 = float(model_error) ** 2
        self.tau_d = float(tau_d)
        self.bias_sigma = float(bias_sigma)
        self.bias_tau = float(bias_tau)
        self.history = float(history)
        self.reset_after = float(reset_after)
        self.wide_sigma, self.wide_inflation = float(wide_sigma), float(wide_inflation)
        self._init_var = float(init_sigma) ** 2
        self.engine = engine
        # the cross-check engine (estimation.filterpy_engine) lives off the hot path; None: fast
        self._engine = None
        if engine == "filterpy":
            from estimation.filterpy_engine import FilterpyEngine

            self._engine = FilterpyEngine(len(self.joints))

        nan = math.nan
        self._s: list[list[float]] = [
            [0.0, 0.0, 0.0, sigma0 ** 2, 0.0, 0.0, rate_sigma0 ** 2, 0.0, bias_sigma ** 2, nan, nan, 0.0]
            for _ in self.joints]
        if q0:
            for n, v in q0.items():
                i = self._joint(n, "q0")
                v = _num(v, f"q0[{n!r}]")
                if not math.isfinite(v):
                    raise EstimationError(f"q0[{n!r}] = {v} must be finite (rad)")
                self._s[i][_Q] = v
        self._t: float | None = None
        # Offline smoothing traces the composite transition since the last event, [f00, f01, f11, f22].
        self._trace: list[list[float]] | None = None
        # Command log per joint: times (s) and the servo targets q* (rad) from then on.
        self._cmd_t: list[list[float]] = [[] for _ in self.joints]
        self._cmd_q: list[list[float]] = [[] for _ in self.joints]
        # History for late readings: (t, kind, payload, decisions, snapshot after the event).
        self._hist: deque = deque()
        self._base = None  # snapshot just before the oldest history entry
        self.stats: dict = {"accepted": 0, "rejected": 0, "resets": 0, "no_info": 0, "late": 0,
                            "too_late": 0,
                            "joints": {n: {"accepted": 0, "rejected": 0, "resets": 0} for n in self.joints}}
        self.last_nis: dict[str, float] = {}
        self.last_decision: dict[str, str] = {}

    # ----------------------------------------------------------------------------------------
    # Public interface

    @property
    def time(self) -> float | None:
        """The filter's time (s): the latest predict or reading; None before the first."""
        return self._t

    def command(self, t: float, u: dict[str, float]) -> None:
        """Log commanded goals ``u`` (rad per joint name) sent at time ``t`` (s).

        They drive the model from ``t + dead_time`` on. ``t`` may lie in the past (within
        ``history``): a later replay uses the log.
        """
        t = self._check_time(t, "command")
        for n, v in u.items():
            i = self._joint(n, "command")
            v = _num(v, f"command for joint {n!r}")
            if not math.isfinite(v):
                raise EstimationError(f"command for joint {n!r} at t = {t:.6f} s is {v}; send a finite goal (rad)")
            ts, qs = self._cmd_t[i], self._cmd_q[i]
            k = bisect.bisect_right(ts, t)
            ts.insert(k, t)
            qs.insert(k, self.models[i].target(v))

    def predict(self, t: float, u: dict[str, float] | None = None) -> None:
        """Bring the estimate forward to time ``t`` (s).

        ``u`` (rad per joint name, optional) are the goals sent at the filter's previous event
        and held until ``t`` (the usual loop: predict(now, last command); update(reading)); a
        joint left out keeps its previous goal. Time must not run backwards.
        """
        t = self._check_time(t, "predict")
        if self._t is not None and t < self._t:
            raise EstimationError(
                f"predict: time ran backwards, t = {t:.6f} s < filter time {self._t:.6f} s; "
                "pass monotonic times (time.monotonic() or the simulated clock)")
        if u:
            self.command(self._t if self._t is not None else t, u)
        if self._t is None:
            self._t = t
        self._advance(t)
        self._record(t, "p", None, None)

    def update(self, measurement) -> bool:
        """Apply one sensor reading (any object with ``.t`` s, ``.q`` and ``.sigma`` dicts, rad).

        A joint whose σ is missing or infinite carries no information (so does one whose value
        and σ are both NaN: a gap in a recording). A reading older than the
        filter's time is applied at its image time (see the module docstring); one older than
        the ``history`` window is dropped and counted in ``stats['too_late']``.
        Returns True when every joint reading with information was accepted.
        """
        t, readings = self._parse(measurement)
        if self._t is None:
            self._t = t
        if t >= self._t:
            self._advance(t)
            dec = self._apply(t, readings)
            self._count(dec, None)
            self._record(t, "m", readings, dec)
            return self._accepted(dec)
        return self._late(t, readings)

    @property
    def state(self) -> tuple[dict[str, float], dict[str, float], dict[str, np.ndarray]]:
        """(q rad, q̇ rad/s, P) per joint name at the filter's time; P is the 2×2 covariance of
        (q, q̇) in rad², rad²/s, rad²/s²."""
        q, qd, P = {}, {}, {}
        t = self._t
        for i, n in enumerate(self.joints):
            s = self._s[i]
            target = self._target_at(i, t) if t is not None else None
            if target is None:
                v, dv = 0.0, 0.0
            else:
                v, dv = self.models[i].rate(s[_Q], target)
            q[n] = s[_Q]
            qd[n] = v + s[_D]
            # q̇ = m(q) + d: J = [[1, 0], [dv, 1]]; P' = J P Jᵀ.
            p00, p01, p11 = s[_P00], s[_P01], s[_P11]
            c01 = dv * p00 + p01
            c11 = dv * dv * p00 + 2 * dv * p01 + p11
            P[n] = np.array([[p00, c01], [c01, c11]])
        return q, qd, P

    @property
    def bias(self) -> dict[str, tuple[float, float]]:
        """The sensor's persistent error b per joint: (estimate rad, σ rad)."""
        return {n: (s[_B], math.sqrt(s[_P22])) for n, s in zip(self.joints, self._s)}

    @property
    def sigma(self) -> dict[str, float]:
        """σ of each joint angle (rad)."""
        return {n: math.sqrt(self._s[i][_P00]) for i, n in enumerate(self.joints)}

    def staleness(self, t: float, joint: str | None = None) -> float:
        """Seconds since the image time of the last accepted reading at time ``t`` (s): of the
        given joint, or the worst joint. ``inf`` before any accepted reading (the watchdog's
        signal)."""
        t = self._check_time(t, "staleness")
        idx = [self._joint(joint, "staleness")] if joint is not None else range(len(self.joints))
        worst = 0.0
        for i in idx:
            ta = self._s[i][_TACC]
            if math.isnan(ta):
                return math.inf
            worst = max(worst, t - ta)
        return worst

    # ----------------------------------------------------------------------------------------
    # Validation

    def _joint(self, name, where: str) -> int:
        try:
            return self._index[name]
        except (KeyError, TypeError):
            raise EstimationError(
                f"{where}: unknown joint {name!r}; this filter's joints are {self.joints}") from None

    @staticmethod
    def _check_time(t, where: str) -> float:
        t = _num(t, f"{where}: time")
        if not math.isfinite(t):
            raise EstimationError(f"{where}: time {t} s is not finite; stamp readings with their image time (s)")
        return t

    def _parse(self, m) -> tuple[float, dict[int, tuple[float, float]]]:
        try:
            t, qs, sig = m.t, m.q, m.sigma
        except AttributeError:
            raise EstimationError(
                f"update: {type(m).__name__} is not a measurement; it needs .t (s), .q and .sigma "
                "(dicts per joint name, rad)") from None
        t = self._check_time(t, "measurement")
        if not hasattr(qs, "items") or not hasattr(sig, "get"):
            raise EstimationError(f"measurement at t = {t:.6f} s: .q and .sigma must be dicts per joint name")
        out: dict[int, tuple[float, float]] = {}
        for n in sig:
            if n not in qs:
                self._joint(n, f"measurement at t = {t:.6f} s")
        for n, z in qs.items():
            i = self._joint(n, f"measurement at t = {t:.6f} s")
            s = sig.get(n, math.inf)
            s = _num(s, f"measurement at t = {t:.6f} s: sigma of joint {n!r}")
            if math.isnan(s) and math.isnan(_num(z, f"measurement at t = {t:.6f} s: joint {n!r}")):
                continue  # neither value nor σ: a gap (a recording's missing entry), no information
            if math.isnan(s):
                raise EstimationError(
                    f"measurement at t = {t:.6f} s: sigma of joint {n!r} is NaN; send inf for 'no information'")
            if s <= 0:
                raise EstimationError(
                    f"measurement at t = {t:.6f} s: sigma of joint {n!r} = {s} rad must be > 0 "
                    "(inf means no information)")
            if math.isinf(s):
                continue
            z = _num(z, f"measurement at t = {t:.6f} s: joint {n!r}")
            if not math.isfinite(z):
                raise EstimationError(
                    f"measurement at t = {t:.6f} s: joint {n!r} reads {z} with sigma {s} rad; "
                    "a reading without a value must carry sigma = inf")
            r = s * s
            if s > self.wide_sigma:
                r *= self.wide_inflation  # its error is the pose's, shared by the frames to come
            out[i] = (z, r)
        return t, out

    # ----------------------------------------------------------------------------------------
    # Prediction

    def _target_at(self, i: int, t: float) -> float | None:
        """Servo target in force at the servo at time t (the command of t − dead_time)."""
        ts = self._cmd_t[i]
        k = bisect.bisect_right(ts, t - self.models[i].dead_time)
        return self._cmd_q[i][k - 1] if k else None

    def _advance(self, t1: float) -> None:
        t0 = self._t
        if t1 > t0:
            for i in range(len(self.joints)):
                self._advance_joint(i, t0, t1)
        self._t = t1

    def _advance_joint(self, i: int, t0: float, t1: float) -> None:
        m = self.models[i]
        ts, qs = self._cmd_t[i], self._cmd_q[i]
        D = m.dead_time
        # The servo sees commands D late: split [t0, t1] where the seen goal changes.
        k = bisect.bisect_right(ts, t0 - D)
        target = qs[k - 1] if k else None
        a = t0
        while k < len(ts) and ts[k] + D < t1:
            b = ts[k] + D
            if b > a:
                self._step(i, b - a, target)
                a = b
            target = qs[k]
            k += 1
        if t1 > a:
            self._step(i, t1 - a, target)

    def _step(self, i: int, dt: float, target: float | None) -> None:
        s = self._s[i]
        q = s[_Q]
        if target is None:
            # No goal in force: free (constant velocity) before any command; after the first
            # command but inside its dead time, the servo still holds where it was.
            free = not self._cmd_t[i]
            qn, E, disp = q, 1.0, 0.0
            phi = 1.0 if free or self.tau_d == math.inf else math.exp(-dt / self.tau_d)
            qc = self._qc_free if free else self._qc
        else:
            qn, E = self.models[i].propagate(q, target, dt)
            phi, qc = (math.exp(-dt / self.tau_d) if self.tau_d != math.inf else 1.0), self._qc
            disp = qn - q
        # Q: continuous white noise on (q, d) + random walk + model error of the displacement.
        dt2 = dt * dt
        q00 = qc * dt2 * dt / 3.0 + self._walk2 * dt + self._kappa2 * disp * disp
        q01 = qc * dt2 / 2.0
        q11 = qc * dt
        bs = self.bias_sigma
        if bs > 0.0:
            psi = math.exp(-dt / self.bias_tau)
            q22 = bs * bs * (1.0 - psi * psi)
        else:
            psi, q22 = 1.0, 0.0
        if self._trace is not None:
            f = self._trace[i]  # F_total ← F_step · F_total ([f00, f01, f11, f22] of a block-triangular F)
            f[0], f[1], f[2], f[3] = E * f[0], E * f[1] + dt * f[2], phi * f[2], psi * f[3]
        if self._engine is not None:
            self._engine.predict(i, s, qn, E, dt, phi, psi, q00, q01, q11, q22)
            return
        d = s[_D]
        p00, p01, p02, p11, p12 = s[_P00], s[_P01], s[_P02], s[_P11], s[_P12]
        # F = [[E, dt, 0], [0, phi, 0], [0, 0, psi]];  P' = F P Fᵀ + Q
        a00 = E * p00 + dt * p01
        a01 = E * p01 + dt * p11
        s[_Q] = qn + dt * d
        s[_D] = phi * d
        s[_B] *= psi
        s[_P00] = a00 * E + a01 * dt + q00
        s[_P01] = a01 * phi + q01
        s[_P02] = (E * p02 + dt * p12) * psi
        s[_P11] = phi * phi * p11 + q11
        s[_P12] = phi * psi * p12
        s[_P22] = psi * psi * s[_P22] + q22

    # ----------------------------------------------------------------------------------------
    # Update

    def _apply(self, t: float, readings: dict[int, tuple[float, float]]) -> dict[int, str]:
        dec: dict[int, str] = {}
        gate = self.gate_nis
        for i, (z, r) in readings.items():
            s = self._s[i]
            y = z - s[_Q] - s[_B]
            S = s[_P00] + 2.0 * s[_P02] + s[_P22] + r
            nis = y * y / S
            self.last_nis[self.joints[i]] = nis
            if nis > (gate if s[_RUNN] < 2 else self.gate_nis_after_reject):
                if math.isnan(s[_RUN0]):
                    s[_RUN0] = t
                s[_RUNN] += 1
                if t - s[_RUN0] < self.reset_after:
                    dec[i] = REJECTED
                    continue
                # Rejected for too long: the model, not the sensor, is wrong (a stall, a push, a
                # bad calibration). Inflate q, and d enough to hold the offset against the servo
                # model's pull (q − q* = tau·d at rest), and take the reading.
                s[_P00] = max(s[_P00], y * y)
                s[_P11] = max(s[_P11], (y / self.models[i].tau) ** 2)
                s[_P01] = s[_P02] = s[_P12] = 0.0
                dec[i] = RESET
            else:
                dec[i] = ACCEPTED
            s[_RUN0] = math.nan
            s[_RUNN] = 0.0
            first = math.isnan(s[_TACC])
            s[_TACC] = t if first else max(s[_TACC], t)
            if self._engine is not None:
                self._engine.update(i, s, z, r)
                if first:
                    s[_P00] = max(s[_P00], self._init_var)
                continue
            p00, p01, p02, p11, p12, p22 = s[_P00], s[_P01], s[_P02], s[_P11], s[_P12], s[_P22]
            h0, h1, h2 = p00 + p02, p01 + p12, p02 + p22  # P Hᵀ, H = [1, 0, 1]
            S = h0 + h2 + r
            k0, k1, k2 = h0 / S, h1 / S, h2 / S
            s[_Q] += k0 * y
            s[_D] += k1 * y
            s[_B] += k2 * y
            # P − K S Kᵀ (filterpy's Joseph form gives the same to rounding; tests check).
            s[_P00] = p00 - k0 * h0
            s[_P01] = p01 - k0 * h1
            s[_P02] = p02 - k0 * h2
            s[_P11] = p11 - k1 * h1
            s[_P12] = p12 - k1 * h2
            s[_P22] = p22 - k2 * h2
            if first:
                s[_P00] = max(s[_P00], self._init_var)
        for i, n in enumerate(self.joints):
            self.last_decision[n] = dec.get(i, NO_INFO)
        return dec

    @staticmethod
    def _accepted(dec: dict[int, str]) -> bool:
        return bool(dec) and all(d != REJECTED for d in dec.values())

    def _count(self, dec: dict[int, str] | None, old: dict[int, str] | None) -> None:
        st = self.stats
        for d, sg in ((old, -1), (dec, 1)):
            if d is None:
                continue
            if not d:
                st["no_info"] += sg
            for i, k in d.items():
                js = st["joints"][self.joints[i]]
                key = "rejected" if k == REJECTED else "accepted"
                st[key] += sg
                js[key] += sg
                if k == RESET:
                    st["resets"] += sg
                    js["resets"] += sg

    # ----------------------------------------------------------------------------------------
    # History and late readings

    def _snapshot(self):
        return (self._t, [s[:] for s in self._s])

    def _restore(self, snap) -> None:
        self._t = snap[0]
        self._s = [s[:] for s in snap[1]]

    def _record(self, t: float, kind: str, payload, dec) -> None:
        h = self._hist
        h.append([t, kind, payload, dec, self._snapshot()])
        horizon = self._t - self.history
        while len(h) > 1 and h[0][0] < horizon:
            self._base = h.popleft()[4]
        self._prune_commands()

    def _prune_commands(self) -> None:
        if self._base is None:
            return
        tb = self._base[0]
        for i, m in enumerate(self.models):
            ts = self._cmd_t[i]
            # Keep the goal in force at the base time (seen D late) and everything after.
            k = bisect.bisect_right(ts, tb - m.dead_time) - 1
            if k > 0:
                del ts[:k]
                del self._cmd_q[i][:k]

    def _late(self, t: float, readings) -> bool:
        h = self._hist
        # Insert after every event at or before t (same order as if it had come in time).
        k = len(h)
        while k > 0 and h[k - 1][0] > t:  # late readings are usually only a frame or two late
            k -= 1
        if k == 0:
            if self._base is None or t < self._base[0]:
                self.stats["too_late"] += 1
                for n in self.joints:
                    self.last_decision[n] = "too-late"
                return False
            self._restore(self._base)
        else:
            self._restore(h[k - 1][4])
        self.stats["late"] += 1
        self._advance(t)
        dec = self._apply(t, readings)
        self._count(dec, None)
        last = dict(self.last_decision), dict(self.last_nis)
        entry = [t, "m", readings, dec, self._snapshot()]
        for e in itertools.islice(h, k, None):
            self._advance(e[0])
            if e[1] == "m":
                nd = self._apply(e[0], e[2])
                self._count(nd, e[3])
                e[3] = nd
            e[4] = self._snapshot()
        h.insert(k, entry)
        # The caller asked about this reading: report its decisions, not the replayed ones'.
        self.last_decision, self.last_nis = last
        return self._accepted(dec)
