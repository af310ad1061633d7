"""Sensorless servo calibration: identify each joint's servo through the camera alone.

No encoder is trusted: the only measurement of a joint is the trained sensor (``i2j.JointSensor``)
looking at the arm. Per joint, ``calibrate`` finds the model of ``controller.servo_response``::

    q = offset + gain · slack_b(servo_{τ, v, d}(u(t − dead_time)))

and the vision latency, in four steps:

1. **Probe.** A coarse staircase over the joint's range; at each level the sensor's σ and the local
   slope dq/du say where the sensor sees the joint. The tendon slack of the arm (as in the real
   photographs) makes whole stretches of a range invisible; the excitation keeps to the longest
   visible stretch (``--span`` narrows it further).
2. **Designed excitation** inside that window: a slow staircase sweep up, down and up again (the
   static map and its hysteresis, each level held until settled) and steps of two sizes around the
   window's centre, half continuing the last motion and half reversing it (the time constant and
   dead time from the former, backlash from the late start of the latter). Step times are
   dithered inside a frame period, so thirty frames a second sample the response at many phases.
3. **Fit.** Weighted nonlinear least squares of the whole record against the exact response of the
   model (``scipy.optimize.least_squares``, soft-L1 loss so a few glitched frames do not pull it,
   weights 1/σ of each frame; frames the sensor disowns (σ above ``sigma_max``) are left out),
   started from a linear fit of the settled levels; several starts split the hysteresis between
   dead band and backlash. Uncertainty: a moving-block bootstrap of the residuals (blocks keep the
   sensor's correlated errors together), refitted ``n_boot`` times: the standard deviation of each
   parameter is its stated σ.
4. **Trust.** The calibration is trusted only if the window is wide enough, enough frames were
   usable, the residuals are small and every parameter's σ is inside its tolerance
   (:data:`TOLERANCE`). Otherwise it says why and writes nothing. A cross-check against the
   probe's readings outside the window decides the static map (offset, gain) alone: where it
   fails, the joint is written with ``static_map_trusted = false`` (the loop learns that map
   online) and the run warns.

Output: ``CALIB.toml`` (format in ``controller.calibration``), a summary
``{"trusted", "joints": {joint: {"offset", "gain", "backlash", "deadband", "tau", "dead_time",
"sigma": {...}, ...}}, "vision_latency", ...}`` and, with ``--report DIR``, plots and the raw record.

Everything runs on the rig's clock: simulated time on the simulated rig (a 20 s excitation takes a
few seconds of CPU), real time on a real one.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from controller.blind import SEEN_SIGMA, SEEN_SIGMA_CEILING
from controller.calibration import (CalibrationError, Compensator, JOINT_KEYS, load_calibration, new_calibration,
                                    save_calibration)
from controller.servo_response import PARAMS, ServoResponse, simulate

__all__ = ["ExcitationPlan", "ExcitationRecord", "JointFit", "TOLERANCE", "calibrate", "cross_check",
           "design_excitation", "fit_joint", "load_calibration", "loop_comparison", "Compensator", "record_excitation",
           "choose_window", "summary", "write_report"]

#: Largest standard error (bootstrap σ) a trusted calibration may carry, per parameter (rad, s);
#: ``tau`` also relative (the larger of the two applies).
TOLERANCE = {"offset": 0.01, "gain": 0.03, "backlash": 0.02, "deadband": 0.02, "tau": 0.005, "dead_time": 0.01}
TAU_REL_TOLERANCE = 0.07
#: Largest RMS of the residuals (rad) of a trusted fit.
MAX_RESIDUAL_RMS = 0.08
#: Narrowest window (command rad) the static map may be fitted over.
MIN_SPAN = 0.5
#: Fewest usable frames per joint.
MIN_FRAMES = 150
#: A sensor whose σ is above this (rad) over the whole range is not used at all
#: (``controller.blind.SEEN_SIGMA_CEILING``; the floor of the σ cut is ``SEEN_SIGMA``).
SIGMA_CEILING = SEEN_SIGMA_CEILING
#: Largest RMS (rad) by which the probe's readings outside the window may miss the fitted model.
MAX_CROSS_RMS = 0.06
#: Least motion (rad) the readings must show over the excitation (5th to 95th percentile): half of
#: ``MIN_SPAN``. Readings that hardly change say nothing of the servo, however well a model fits
#: them (measured: the shipped ``sim`` model on a joint a with 1.5 rad of backlash and 0.6 rad of
#: dead band read it constant, and the fit came out with gain 0.001 and a σ of 1e-15).
MIN_MOTION = 0.25


# --------------------------------------------------------------------------------------------
# Excitation design


@dataclass
class ExcitationPlan:
    """What to command (rad, s). Levels and steps are relative to the chosen window."""

    sweep_step: float = 0.1       # rad between staircase levels
    sweep_dwell: float = 0.3      # s per level
    # rad: step sizes, from inside the servo's linear band to speed-limited; the small ones
    # reverse through part of the slack, which is what tells backlash from dead band
    step_sizes: tuple = (0.4, 0.8, 1.1)
    steps_per_size: int = 12      # half of them reversals
    step_dwell: float = 0.45      # s after each step
    probe_step: float = 0.25      # rad between probe levels
    probe_dwell: float = 0.2      # s per probe level
    settle: float = 0.8           # s for each of the two settling moves before the record counts
    dither: bool = True           # step times at random phases of the frame period
    max_window: float = 2.5       # rad: the widest window excited (centred in the visible stretch)
    edge_margin: float = 0.15     # rad kept clear of the ends of the visible stretch (slack beyond)
    seed: int = 0


def design_excitation(lo: float, hi: float, plan: ExcitationPlan, fps: float = 30.0) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The command schedule inside the window ``[lo, hi]`` (rad).

    Returns ``(t, u, phase)``: ``[K]`` command times (s from the start), ``[K]`` commands (rad) and
    a phase label per command (``"settle"``, ``"sweep"`` or ``"step"``).
    """
    if not hi > lo:
        raise ValueError(f"excitation window [{lo}, {hi}] is empty")
    rng = np.random.default_rng(plan.seed)
    ts: list[float] = []
    us: list[float] = []
    ph: list[str] = []
    t = 0.0

    def add(u: float, dwell: float, phase: str) -> None:
        nonlocal t
        jitter = float(rng.uniform(0, 1.0 / fps)) if plan.dither else 0.0
        ts.append(t + jitter)
        us.append(float(np.clip(u, lo, hi)))
        ph.append(phase)
        t += dwell

    # Settle: come down onto ``lo`` from above, so the fit knows the state it starts from (servo a
    # dead band above lo, slack taken up on the upper side) without knowing where the servo was.
    add(min(hi, lo + 0.5), plan.settle, "settle")
    add(lo, plan.settle, "settle")
    n = max(2, int(round((hi - lo) / plan.sweep_step)))
    levels = np.linspace(lo, hi, n + 1)
    for u in levels[1:]:
        add(u, plan.sweep_dwell, "sweep")
    for u in levels[-2::-1]:
        add(u, plan.sweep_dwell, "sweep")
    c = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    for amp in plan.step_sizes:
        a = min(amp, 0.95 * half)
        # from lo upward to c - a, then 0, +a, 0, -a, 0, +a ...: half the steps continue the last
        # motion, half reverse it
        add(c - a, plan.step_dwell, "step")
        seq = [0.0, a, 0.0, -a]
        for i in range(plan.steps_per_size):
            add(c + seq[i % 4], plan.step_dwell, "step")
    return np.array(ts), np.array(us), ph


# --------------------------------------------------------------------------------------------
# Running the excitation on a rig


@dataclass
class ExcitationRecord:
    """One joint's excitation as commanded and as the sensor saw it (rad, s).

    ``t_cmd``/``u_cmd`` ``[K]``: when the command changed and to what; ``t``, ``y``, ``sigma``
    ``[N]``: image time, sensor value and σ of each frame; ``delivery`` ``[N]`` s from image time
    to the frame in hand, ``compute`` ``[N]`` s of sensor computation (wall clock); ``truth`` ``[N]``
    the true joint where the rig knows it (simulation), else None.
    """

    joint: str
    t_cmd: np.ndarray
    u_cmd: np.ndarray
    phase_cmd: list[str]
    t: np.ndarray
    y: np.ndarray
    sigma: np.ndarray
    delivery: np.ndarray
    compute: np.ndarray
    truth: np.ndarray | None = None
    window: tuple[float, float] = (math.nan, math.nan)

    def phase_of_samples(self) -> np.ndarray:
        """The phase label of the command in force at each frame, ``[N]``."""
        idx = np.searchsorted(self.t_cmd, self.t, side="right") - 1
        labels = np.array(["before"] + list(self.phase_cmd), dtype=object)
        return labels[idx + 1]

    def save(self, path: str | Path) -> None:
        np.savez_compressed(path, t_cmd=self.t_cmd, u_cmd=self.u_cmd, phase_cmd=np.array(self.phase_cmd),
                            t=self.t, y=self.y, sigma=self.sigma, delivery=self.delivery, compute=self.compute,
                            truth=self.truth if self.truth is not None else np.array([]),
                            window=np.array(self.window), joint=np.array(self.joint))

    @classmethod
    def load(cls, path: str | Path) -> "ExcitationRecord":
        z = np.load(path, allow_pickle=False)
        truth = z["truth"] if z["truth"].size else None
        return cls(joint=str(z["joint"]), t_cmd=z["t_cmd"], u_cmd=z["u_cmd"], phase_cmd=[str(x) for x in z["phase_cmd"]],
                   t=z["t"], y=z["y"], sigma=z["sigma"], delivery=z["delivery"], compute=z["compute"],
                   truth=truth, window=tuple(float(x) for x in z["window"]))


def _run_schedule(rig, sensor, joint: str, t_rel: np.ndarray, u: np.ndarray, hold: dict[str, float],
                  tail: float) -> dict[str, list]:
    """Command ``joint`` along the schedule (others held), reading every frame until ``tail`` s
    after the last command. Returns lists of times, values, σ, delivery, compute, truth."""
    clock, cam = rig.clock, rig.camera
    for name, q in hold.items():
        rig.servos[name].command(q)
    servo = rig.servos[joint]
    t0 = clock.now()
    t_abs = t0 + np.asarray(t_rel, float)
    t_end = t_abs[-1] + tail
    out: dict[str, list] = {k: [] for k in ("t_cmd", "t", "y", "sigma", "delivery", "compute", "truth")}
    k = 0
    while True:
        # issue every command due before the next frame (~one period ahead) at its own time
        period = 1.0 / max(1.0, float(getattr(cam, "fps", 30.0) or 30.0))
        while k < len(t_abs) and t_abs[k] <= clock.now() + period:
            if t_abs[k] > clock.now():
                clock.sleep_until(float(t_abs[k]))
            out["t_cmd"].append(clock.now())
            servo.command(float(u[k]))
            k += 1
        frame = cam.read()
        delivered = clock.now()
        c0 = time.perf_counter()
        m = sensor.measure(frame)
        compute = time.perf_counter() - c0
        truth = rig.truth() if hasattr(rig, "truth") else None
        out["t"].append(float(m.t))
        out["y"].append(float(m.q[joint]))
        out["sigma"].append(float(m.sigma[joint]))
        out["delivery"].append(delivered - float(frame.t))
        out["compute"].append(compute)
        out["truth"].append(float(truth[joint]) if truth and joint in truth else math.nan)
        if frame.t >= t_end and k >= len(t_abs):
            break
    return out


def _servo_check(rig, joint: str) -> None:
    """``CalibrationError`` where the open ``rig`` has no servo for ``joint`` (the sensor's joints
    were checked before anything moved: :func:`_joints_to_calibrate`)."""
    if joint not in rig.servos:
        raise CalibrationError(f"the rig has no servo for joint {joint!r}; its joints are {sorted(rig.servos)}")


def record_probe(rig, sensor, joint: str, lo: float, hi: float, plan: ExcitationPlan,
                 hold: dict[str, float], below: float | None = None) -> dict[str, np.ndarray]:
    """A coarse staircase over ``[lo, hi]`` (rad): per level the command, the median sensor value
    and the median σ over the level's settled second half. Returns arrays ``u``, ``y``, ``sigma``."""
    n = max(2, int(math.ceil((hi - lo) / plan.probe_step)))
    levels = np.linspace(lo, hi, n + 1)
    # the first level is held longer (the servo may come from anywhere in its range) and, where
    # the limits leave room (``below``, rad), approached from below: then every step continues the
    # motion and the servo's own hysteresis does not flatten the first steps like a slack would
    pre = [] if below is None or below >= lo else [float(below)]
    cmd = np.concatenate([pre, levels])
    t_first = plan.settle * len(pre)  # when the first level is commanded
    t_rel = np.concatenate([[0.0] * len(pre), [t_first],
                            t_first + plan.settle + np.arange(len(levels) - 1) * plan.probe_dwell])
    raw = _run_schedule(rig, sensor, joint, t_rel, cmd, hold, tail=plan.probe_dwell)
    t_cmd = np.array(raw["t_cmd"])[len(pre):]
    t, y, s = (np.array(raw[k]) for k in ("t", "y", "sigma"))
    ys, ss = [], []
    for i in range(len(levels)):
        a = (t_cmd[i + 1] if i + 1 < len(t_cmd) else t_cmd[i] + plan.probe_dwell) - 0.5 * plan.probe_dwell
        b = t_cmd[i + 1] if i + 1 < len(t_cmd) else t_cmd[i] + plan.probe_dwell
        sel = (t >= a) & (t < b + 1e-9)
        ys.append(float(np.median(y[sel])) if sel.any() else math.nan)
        ss.append(float(np.median(s[sel])) if sel.any() else math.nan)
    return {"u": levels, "y": np.array(ys), "sigma": np.array(ss),
            "raw": {"t_cmd": t_cmd, "u_cmd": levels, "t": t, "y": y, "sigma": s}}


def sigma_threshold(probe_sigma, sigma_max: float = SEEN_SIGMA, rel: float = 1.3, ceiling: float = SIGMA_CEILING) -> float:
    """The σ (rad) above which a frame counts as not seen: ``sigma_max``, or ``rel`` × the
    sensor's own good σ (the lower quartile over the probe) where the sensor states a larger σ
    everywhere (a cautious σ head), but never above ``ceiling``: a sensor that claims more than
    that everywhere is too poor to calibrate with."""
    s = np.asarray(probe_sigma, float)
    s = s[np.isfinite(s)]
    if not len(s):
        return sigma_max
    return float(min(ceiling, max(sigma_max, rel * np.percentile(s, 25))))


def choose_window(probe: dict[str, np.ndarray], sigma_max: float, min_slope: float = 0.4,
                  enough: float = math.inf) -> tuple[float, float] | None:
    """The longest command interval (rad) where the sensor sees the joint: σ below ``sigma_max``
    and the probe's local slope dq/du at least ``min_slope`` × the median slope (slack makes it flat).
    Intervals at least ``enough`` rad long count as equally long (the excitation uses no more),
    and among those the one nearest command 0 wins: the offset is the joint at command 0, so a
    window far from it extrapolates any error of the fitted gain into the offset. None when no
    two neighbouring levels qualify."""
    u, y, s = probe["u"], probe["y"], probe["sigma"]
    if len(u) < 2:
        return None
    slope = np.diff(y) / np.diff(u)
    med = np.nanmedian(np.abs(slope)) if np.isfinite(slope).any() else math.nan
    sign = np.sign(np.nanmedian(slope)) if np.isfinite(slope).any() else 1.0
    steep = np.isfinite(slope) & (sign * slope >= min_slope * med)
    # the first step reverses the approach to the first level: the servo's own hysteresis
    # flattens it, which is not the sensor's blindness
    steep[0] = np.isfinite(slope[0]) and sign * slope[0] > 0
    ok_seg = steep & (s[:-1] <= sigma_max) & (s[1:] <= sigma_max)
    runs, cur = [], None
    for i, ok in enumerate(ok_seg):
        if ok:
            cur = (cur[0], i + 1) if cur else (i, i + 1)
        elif cur:
            runs.append(cur)
            cur = None
    if cur:
        runs.append(cur)
    if not runs:
        return None

    def key(r):
        lo, hi = float(u[r[0]]), float(u[r[1]])
        return (min(hi - lo, enough), -max(lo, -hi, 0.0))

    best = max(runs, key=key)
    return float(u[best[0]]), float(u[best[1]])


def record_excitation(rig, sensor, joint: str, window: tuple[float, float], plan: ExcitationPlan,
                      hold: dict[str, float], tick: float | None = None) -> ExcitationRecord:
    """Run the designed excitation of ``joint`` inside ``window`` (rad) and record what the sensor saw.

    ``tick`` (rad): the servo's goal resolution; commands are rounded to it, so the model sees
    the goals the servo really takes."""
    fps = float(getattr(rig.camera, "fps", 30.0) or 30.0)
    t_rel, u, phase = design_excitation(window[0], window[1], plan, fps=fps)
    if tick:
        u = np.round(u / tick) * tick
    raw = _run_schedule(rig, sensor, joint, t_rel, u, hold, tail=plan.step_dwell)
    truth = np.array(raw["truth"])
    return ExcitationRecord(joint=joint, t_cmd=np.array(raw["t_cmd"]), u_cmd=u, phase_cmd=phase,
                            t=np.array(raw["t"]), y=np.array(raw["y"]), sigma=np.array(raw["sigma"]),
                            delivery=np.array(raw["delivery"]), compute=np.array(raw["compute"]),
                            truth=truth if np.isfinite(truth).any() else None, window=tuple(window))


# --------------------------------------------------------------------------------------------
# Fitting


@dataclass
class JointFit:
    """The fitted response of one joint with its bootstrap σ (rad, s) and diagnostics."""

    joint: str
    params: ServoResponse
    sigma: dict[str, float]
    residual_rms: float           # rad, over the frames used
    chi2_dof: float               # of the σ-weighted residuals
    frames: int                   # used
    frames_total: int
    span: tuple[float, float]     # command window, rad
    static: dict[str, float]      # the settled-level linear fit (start of the nonlinear one)
    reasons: list[str] = field(default_factory=list)
    cross: dict | None = None     # the probe's readings outside the window against the model
    residuals: np.ndarray | None = None
    used: np.ndarray | None = None
    boot: np.ndarray | None = None
    static_reason: str | None = None  # why the static map (offset, gain) is not trusted, if it is not

    @property
    def trusted(self) -> bool:
        return not self.reasons

    @property
    def static_trusted(self) -> bool:
        """Whether the offset and gain are trusted too (the cross-check), not only the dynamics."""
        return self.static_reason is None

    def values(self) -> dict[str, float]:
        return {k: getattr(self.params, k) for k in JOINT_KEYS}


def fit_static(rec: ExcitationRecord, settle: float = 0.15, sigma_max: float = math.inf) -> dict[str, float]:
    """Linear fit of the settled sweep levels: ``y = gain · u + c_dir`` with one intercept per
    approach direction. Returns offset (the mean intercept, rad), gain, hysteresis (command rad:
    ``2·deadband + backlash``), their residual RMS (rad) and the level count."""
    t_cmd, u_cmd = rec.t_cmd, rec.u_cmd
    rows, ys = [], []
    for i in range(1, len(t_cmd)):
        if rec.phase_cmd[i] != "sweep":
            continue
        d = np.sign(u_cmd[i] - u_cmd[i - 1])
        if d == 0:
            continue
        a = t_cmd[i] + settle
        b = t_cmd[i + 1] if i + 1 < len(t_cmd) else t_cmd[i] + 10 * settle
        sel = (rec.t >= a) & (rec.t < b) & (rec.sigma <= sigma_max)
        if sel.sum() == 0:
            continue
        rows.append([u_cmd[i], d > 0, d < 0])
        ys.append(float(np.median(rec.y[sel])))
    if len(rows) < 4:
        return {"offset": math.nan, "gain": math.nan, "hysteresis": math.nan, "rms": math.nan, "levels": len(rows)}
    A = np.array(rows, float)
    y = np.array(ys)
    if A[:, 1].sum() < 2 or A[:, 2].sum() < 2:
        return {"offset": math.nan, "gain": math.nan, "hysteresis": math.nan, "rms": math.nan, "levels": len(rows)}
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    g, c_up, c_dn = coef
    res = y - A @ coef
    return {"offset": float(0.5 * (c_up + c_dn)), "gain": float(g),
            "hysteresis": float((c_dn - c_up) / g) if g else math.nan,
            "rms": float(np.sqrt(np.mean(res ** 2))), "levels": len(rows)}


_LO = np.array([-np.inf, 1e-3, 0.0, 0.0, 0.004, 0.0, 0.2])
_HI = np.array([np.inf, np.inf, 1.0, 0.5, 1.0, 0.3, 50.0])


def start_index(rec: ExcitationRecord) -> int:
    """Index of the last settling command: the fit starts there, the servo at rest on it."""
    k = [i for i, p in enumerate(rec.phase_cmd) if p == "settle"]
    return k[-1] if k else 0


def model_at(p: ServoResponse, rec: ExcitationRecord, t_eval) -> np.ndarray:
    """The model's joint (rad) at ``t_eval`` for the record's commands, starting at rest on the
    last settling command, approached from above (as :func:`design_excitation` arranges)."""
    k = start_index(rec)
    u0 = float(rec.u_cmd[k])
    p0 = u0 + max(p.deadband, 0.0)
    x0 = p0 + max(p.backlash, 0.0) / 2
    return simulate(p, rec.t_cmd[k:], rec.u_cmd[k:], t_eval, p0=p0, x0=x0)


def _residual_fn(rec: ExcitationRecord, used: np.ndarray, sig: np.ndarray, y: np.ndarray):
    t_eval = rec.t[used]

    def f(v):
        return (model_at(ServoResponse.from_vector(v), rec, t_eval) - y) / sig
    return f


def fit_joint(rec: ExcitationRecord, *, sigma_max: float = SEEN_SIGMA, sigma_floor: float = 0.01, n_boot: int = 30,
              block: int = 15, max_speed: float | None = None, seed: int = 0) -> JointFit:
    """Fit the response model to one joint's excitation record (see the module docstring).

    ``sigma_max`` (rad): frames whose σ is larger are left out. ``sigma_floor`` (rad) is added in
    quadrature to each frame's σ (a sensor's σ of 0 must not get infinite weight). ``n_boot``
    bootstrap refits give the σ of each parameter; ``block`` frames per bootstrap block.
    ``max_speed`` (command rad/s), when given, is held fixed instead of fitted.
    """
    N = len(rec.t)
    k0 = start_index(rec)
    t_from = rec.t_cmd[k0 + 1] if k0 + 1 < len(rec.t_cmd) else rec.t_cmd[k0]
    used = np.isfinite(rec.y) & np.isfinite(rec.sigma) & (rec.sigma <= sigma_max) & (rec.t >= t_from)
    sig = np.sqrt(np.maximum(rec.sigma[used], 0) ** 2 + sigma_floor ** 2)
    y = rec.y[used]
    span = (float(np.min(rec.u_cmd)), float(np.max(rec.u_cmd)))
    st = fit_static(rec, sigma_max=sigma_max)
    reasons: list[str] = []
    n_used = int(used.sum())
    if n_used < MIN_FRAMES:
        reasons.append(f"only {n_used} of {N} frames were usable (σ ≤ {sigma_max} rad); need {MIN_FRAMES}")
    if span[1] - span[0] < MIN_SPAN:
        reasons.append(f"the excitation spans {span[1] - span[0]:.3f} rad of command; need at least {MIN_SPAN} rad "
                       "(too little excitation)")
    if not math.isfinite(st["gain"]) or n_used < 10:
        reasons.append("too few settled sweep levels in each direction to fit the static map")
        p = ServoResponse(offset=math.nan if False else 0.0)
        return JointFit(rec.joint, p, {k: math.inf for k in JOINT_KEYS}, math.nan, math.nan, n_used, N, span, st,
                        reasons, used=used)
    free = np.ones(len(PARAMS), bool)
    if max_speed is not None:
        free[PARAMS.index("max_speed")] = False
    solve = _solver(free)
    f_full = _residual_fn(rec, used, sig, y)
    v_hat, r_hat = _best_start(solve, f_full, st, max_speed)
    res = f_full(v_hat)  # σ-weighted
    q_hat = y + res * sig
    resid = y - q_hat
    rms = float(np.sqrt(np.mean(resid ** 2)))
    chi2 = float(np.sum(res ** 2) / max(1, n_used - int(free.sum())))
    boot = _bootstrap(solve, rec, used, sig, v_hat, res, q_hat, n_boot, block, seed)
    sd = np.std(boot, axis=0, ddof=1) if len(boot) > 1 else np.full(len(PARAMS), np.inf)
    params = ServoResponse.from_vector(v_hat)
    sigma = {k: float(sd[i]) for i, k in enumerate(PARAMS)}
    if not r_hat.success:
        reasons.append(f"the fit did not converge ({r_hat.message})")
    if rms > MAX_RESIDUAL_RMS:
        reasons.append(f"residual RMS {rms:.3f} rad exceeds {MAX_RESIDUAL_RMS} rad: the sensor is too poor "
                       "or the model does not describe this joint")
    motion = float(np.subtract(*np.percentile(y, [95, 5])))
    if motion < MIN_MOTION:
        reasons.append(f"the readings move over {motion:.3f} rad only while the command spans {span[1] - span[0]:.2f} "
                       f"rad (need {MIN_MOTION} rad): the joint does not move in the camera's view (a servo that "
                       "does not answer, or a slack wider than the excitation)")
    for k, tol in TOLERANCE.items():
        if k == "tau":
            tol = max(tol, TAU_REL_TOLERANCE * params.tau)
        if not sigma[k] <= tol:
            reasons.append(f"{k} uncertain: σ = {sigma[k]:.4g} exceeds {tol:.4g}")
    return JointFit(rec.joint, params, sigma, rms, chi2, n_used, N, span, st, reasons, residuals=resid,
                    used=used, boot=boot)


def _solver(free: np.ndarray):
    """``solve(v0, fun) -> (v, result)``: the soft-L1 least squares of residual function ``fun``
    over the ``free`` parameters (``PARAMS`` order) from ``v0``, inside the parameters' bounds."""
    from scipy.optimize import least_squares

    def solve(v0, fun):
        v0 = np.clip(v0, _LO + 1e-9, _HI - 1e-9)

        def g(vf):
            v = v0.copy()
            v[free] = vf
            return fun(v)
        r = least_squares(g, v0[free], bounds=(_LO[free], _HI[free]), loss="soft_l1", f_scale=2.5,
                          x_scale=np.array([0.05, 0.05, 0.02, 0.02, 0.02, 0.01, 1.0])[free], diff_step=1e-3,
                          max_nfev=400)
        v = v0.copy()
        v[free] = r.x
        return v, r
    return solve


def _best_start(solve, f_full, st: dict, max_speed: float | None):
    """The best of three fits started from the settled-level fit ``st``, the hysteresis split
    between backlash and dead band in three ways: ``(v, least_squares result)``."""
    hyst = max(0.0, st["hysteresis"])
    best = None
    vmax0 = max_speed if max_speed is not None else 6.2
    for split in (0.1, 0.5, 0.9):  # share of the hysteresis that is backlash
        v0 = np.array([st["offset"], st["gain"], split * hyst, (1 - split) * hyst / 2, 0.05, 0.01, vmax0])
        v, r = solve(v0, f_full)
        if best is None or r.cost < best[1].cost:
            best = (v, r)
    return best


def _bootstrap(solve, rec: ExcitationRecord, used, sig, v_hat, res, q_hat, n_boot: int, block: int,
               seed: int) -> np.ndarray:
    """``[n_boot, len(PARAMS)]`` refits on a moving-block bootstrap of the weighted residuals
    ``res`` around the fit ``q_hat`` (one row of NaN without refits)."""
    n_used = len(res)
    rng = np.random.default_rng(seed)
    boot = []
    nb = int(math.ceil(n_used / block))
    for _ in range(n_boot):
        starts = rng.integers(0, max(1, n_used - block + 1), nb)
        rb = np.concatenate([res[s:s + block] for s in starts])[:n_used]
        y_b = q_hat + rb * sig
        f_b = _residual_fn(rec, used, sig, y_b)
        vb, _ = solve(v_hat, f_b)
        boot.append(vb)
    return np.array(boot) if boot else np.full((1, len(PARAMS)), np.nan)


def cross_check(fit: "JointFit", probe: dict, window: tuple[float, float], sigma_cut: float,
                settle: float = 0.1) -> dict | None:
    """The fitted model against the probe's frames (rad): inside the excitation window and on the
    rest of the range the sensor sees. A linear static map fitted through a sensor whose own
    reading bends (a network's gain or offset that varies over the range) fits its window well and
    misses elsewhere; a servo's map is one line over the whole range. Returns ``{"rms", "bias",
    "rms_inside", "frames", "span"}`` for the outside frames (σ below ``sigma_cut``, at least
    ``settle`` s after a level change), or None where the probe saw nothing outside the window."""
    raw = probe.get("raw")
    if raw is None or len(raw["t_cmd"]) < 2:
        return None
    p = fit.params
    lo = float(raw["u_cmd"][0])
    p0 = lo - max(p.deadband, 0.0)  # the first level was approached from below
    q = simulate(p, raw["t_cmd"], raw["u_cmd"], raw["t"], p0=p0, x0=p0 - max(p.backlash, 0.0) / 2)
    k = np.searchsorted(raw["t_cmd"], raw["t"], side="right") - 1
    ok = (k >= 1) & np.isfinite(raw["y"]) & (raw["sigma"] <= sigma_cut)
    ok &= raw["t"] - raw["t_cmd"][np.clip(k, 0, None)] >= settle
    u_at = raw["u_cmd"][np.clip(k, 0, None)]
    # only where the probe's levels were seen (the window search's criterion), outside the window
    seen = np.zeros(len(raw["t"]), bool)
    yl, sl, ul = probe["y"], probe["sigma"], probe["u"]
    slope = np.diff(yl) / np.diff(ul)
    med = np.nanmedian(np.abs(slope))
    good_level = np.zeros(len(ul), bool)
    for i in range(len(slope)):
        if np.isfinite(slope[i]) and abs(slope[i]) >= 0.4 * med and sl[i] <= sigma_cut and sl[i + 1] <= sigma_cut:
            good_level[i] = good_level[i + 1] = True
    seen = good_level[np.clip(k, 0, len(ul) - 1)]
    inside = (u_at >= window[0]) & (u_at <= window[1])
    out = ok & seen & ~inside
    ins = ok & seen & inside
    if out.sum() < 6:
        return None
    r = raw["y"][out] - q[out]
    ri = raw["y"][ins] - q[ins]
    return {"rms": float(np.sqrt(np.mean(r ** 2))), "bias": float(np.mean(r)),
            "rms_inside": float(np.sqrt(np.mean(ri ** 2))) if ins.any() else math.nan, "frames": int(out.sum()),
            "span": [float(u_at[out].min()), float(u_at[out].max())]}


# --------------------------------------------------------------------------------------------
# The whole procedure


def _joint_range(jcfg, margin: float = 0.1) -> tuple[float, float]:
    return float(jcfg.min) + margin, float(jcfg.max) - margin


def calibrate(rig_cfg, sensor, *, joints: list[str] | None = None, plan: ExcitationPlan | None = None,
              span: tuple[float, float] | None = None, sigma_max: float = SEEN_SIGMA, n_boot: int = 30,
              seed: int = 0, rig=None, progress: Callable[[str], None] | None = None) -> dict:
    """Calibrate the joints of a rig through its camera and ``sensor``.

    Args:
        rig_cfg: ``rig.rigfile.RigConfig``.
        sensor: anything with ``.joints`` and ``.measure(frame) -> Measurement`` (``i2j.JointSensor``).
        joints: which joints (default: every joint the sensor and the rig share).
        span: optional command window (rad) to keep the excitation in; the probe narrows it to
            where the sensor sees the joint.
        rig: an opened rig (default: ``rig.assembly.open_rig(rig_cfg, seed=seed)``, closed after).

    Returns ``{"trusted", "reasons", "warnings", "joints": {name: JointFit}, "records": {name:
    ExcitationRecord}, "probes": {...}, "vision_latency", "delivery_p50", "compute_p50",
    "calibration": dict | None}``; ``warnings`` names each joint whose static map failed the
    cross-check (trusted for its dynamics, ``static_map_trusted = false`` in the calibration).
    """
    plan = plan or ExcitationPlan(seed=seed)
    say = progress or (lambda s: None)
    names = _joints_to_calibrate(rig_cfg, sensor, joints)  # refused before anything moves
    from controller.rig_sensor import ignored_note

    note = ignored_note(sensor, rig_cfg.joint_names)  # the model's readings of joints the rig lacks
    if note:
        say(note)
    own = rig is None
    if own:
        from rig.assembly import open_rig

        rig = open_rig(rig_cfg, realtime=False, seed=seed)
    run = _Run()
    try:
        hold = {j.name: 0.5 * sum(_joint_range(j)) for j in rig_cfg.joints}
        for name in names:
            _calibrate_joint(run, rig, rig_cfg, sensor, name, hold, plan, span, sigma_max, n_boot, seed, say)
        delivery = np.concatenate([r.delivery for r in run.records.values()]) if run.records else np.zeros(1)
        compute = np.concatenate([r.compute for r in run.records.values()]) if run.records else np.zeros(1)
        latency = float(np.median(delivery) + np.median(compute))
    finally:
        if own:
            rig.close()
    verdicts = {n: not joint_reasons(run.reasons, n) and n in run.fits for n in names}
    out = {"trusted": all(verdicts.values()), "verdicts": verdicts, "reasons": run.reasons,
           "warnings": run.warnings, "notes": [note] if note else [], "joints": run.fits, "names": names, "sigma_cut": run.cuts,
           "records": run.records, "probes": run.probes,
           "vision_latency": latency, "delivery_p50": float(np.median(delivery)),
           "compute_p50": float(np.median(compute)), "calibration": None}
    if any(verdicts.values()):  # a refused joint no longer voids the others
        out["calibration"] = _calibration(run, verdicts, rig_cfg, sensor, latency, out["delivery_p50"])
    return out


def joint_reasons(reasons: list[str], name: str) -> list[str]:
    """The reasons (``"joint NAME: ..."``) against trusting joint ``name``, without the prefix."""
    return [r.split(": ", 1)[1] for r in reasons if r.startswith(f"joint {name}: ")]


def _joints_to_calibrate(rig_cfg, sensor, joints: list[str] | None) -> list[str]:
    """The joints asked (default: every rig joint), each one the rig wires and the sensor reads;
    else ``CalibrationError`` (exit status 2). The sensor's readings of joints the rig does not
    wire are ignored."""
    from controller.rig_sensor import unread_joints

    names = list(joints) if joints else list(rig_cfg.joint_names)
    read = list(getattr(sensor, "joints", names))
    unknown = [n for n in names if n not in rig_cfg.joint_names]
    if unknown:
        raise CalibrationError(f"rig {rig_cfg.path} has no joint {unknown}; its joints are {rig_cfg.joint_names}")
    unread = unread_joints(sensor, names)
    if unread:
        raise CalibrationError(f"the sensor model measures joints {read}, the rig has {rig_cfg.joint_names}: no "
                               f"reading for {unread}; calibrate with a model trained on this rig's joints"
                               + ("" if joints or len(unread) == len(names)
                                  else f" (or pass --joints {','.join(n for n in names if n in read)})"))
    return names


@dataclass
class _Run:
    """What ``calibrate`` gathers joint by joint: fits, records, probes, σ cuts (rad), the reasons
    against trusting it and the warnings."""

    fits: dict = field(default_factory=dict)
    records: dict = field(default_factory=dict)
    probes: dict = field(default_factory=dict)
    reasons: list = field(default_factory=list)
    cuts: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)


def _calibrate_joint(run: _Run, rig, rig_cfg, sensor, name: str, hold: dict, plan: ExcitationPlan, span,
                     sigma_max: float, n_boot: int, seed: int, say) -> None:
    """Probe, excite and fit joint ``name`` (the others held at ``hold``, rad) into ``run``;
    the joint is left at its hold position."""
    _servo_check(rig, name)
    jcfg = rig_cfg.joint(name)
    lo, hi = _joint_range(jcfg)
    if span is not None:
        lo, hi = max(lo, span[0]), min(hi, span[1])
    others = {k: v for k, v in hold.items() if k != name}
    say(f"joint {name}: probing [{lo:.2f}, {hi:.2f}] rad")
    if hi - lo < MIN_SPAN:
        run.reasons.append(f"joint {name}: the command window [{lo:.3f}, {hi:.3f}] is {hi - lo:.2f} rad wide; need "
                           f"{MIN_SPAN} rad (too little excitation): widen --span or the joint's limits")
        say(f"joint {name}: not excited (window too narrow)")
        return
    win, s_cut = _window(run, rig, sensor, name, jcfg, (lo, hi), plan, others, sigma_max)
    run.cuts[name] = s_cut
    if win is None or win[1] - win[0] < MIN_SPAN:
        w = 0.0 if win is None else max(0.0, win[1] - win[0])
        med = float(np.nanmedian(run.probes[name]["sigma"])) if name in run.probes else math.nan
        run.reasons.append(f"joint {name}: the sensor sees it over {w:.2f} rad of command only "
                           f"(σ ≤ {s_cut:.3g} rad; its median σ over the range is {med:.3g} rad); need "
                           f"{MIN_SPAN} rad: the sensor is too poor to calibrate with"
                           + (", or the window too narrow (widen --span)" if span is not None else ""))
        say(f"joint {name}: not excited (no window the sensor sees)")
        rig.servos[name].command(hold[name])
        return
    say(f"joint {name}: exciting [{win[0]:.2f}, {win[1]:.2f}] rad")
    rec = record_excitation(rig, sensor, name, win, plan, others, tick=abs(float(jcfg.rad_per_tick)))
    run.records[name] = rec
    say(f"joint {name}: fitting {len(rec.t)} frames")
    fit = fit_joint(rec, sigma_max=s_cut, n_boot=n_boot, seed=seed)
    if name in run.probes and fit.trusted:
        _check_static_map(fit, run.probes[name], win, s_cut)
        if fit.static_reason:
            run.warnings.append(f"joint {name}: {fit.static_reason}")
    run.fits[name] = fit
    run.reasons += [f"joint {name}: {r}" for r in fit.reasons]
    rig.servos[name].command(hold[name])


def _window(run: _Run, rig, sensor, name: str, jcfg, lo_hi: tuple[float, float], plan: ExcitationPlan,
            others: dict, sigma_max: float) -> tuple[tuple[float, float] | None, float]:
    """The excitation window (command rad, or None where the sensor sees no stretch) inside
    ``lo_hi`` and the σ cut (rad) that decided it: from a probe (kept in ``run.probes``) where the
    range holds two probe steps, else the whole range at ``sigma_max``; at most ``plan.max_window``
    wide, centred."""
    lo, hi = lo_hi
    if hi - lo >= 2 * plan.probe_step:
        probe = record_probe(rig, sensor, name, lo, hi, plan, others, below=max(float(jcfg.min), lo - 0.5))
        run.probes[name] = probe
        s_cut = sigma_threshold(probe["sigma"], sigma_max)
        # a stretch as long as the widest window excited is long enough
        win = choose_window(probe, s_cut, enough=plan.max_window)
        if win is not None:  # keep clear of the slack beyond the ends
            win = (max(lo, win[0] + plan.edge_margin), min(hi, win[1] - plan.edge_margin))
    else:
        win, s_cut = (lo, hi), sigma_max
    if win is not None and win[1] - win[0] > plan.max_window:
        c = 0.5 * (win[0] + win[1])
        win = (c - plan.max_window / 2, c + plan.max_window / 2)
    return win, s_cut


def _check_static_map(fit: JointFit, probe: dict, win: tuple[float, float], s_cut: float) -> None:
    """Cross-check a trusted fit's static map against the probe outside the window
    (:func:`cross_check`): ``fit.cross``, and ``fit.static_reason`` where it misses by more than
    :data:`MAX_CROSS_RMS`."""
    fit.cross = cross_check(fit, probe, win, s_cut)
    if fit.cross and fit.cross["rms"] > MAX_CROSS_RMS:
        # The cross-check tests the static map's extrapolation over the range; the dynamics
        # (backlash and dead band: up against down at the same pose, where a pose-dependent sensor
        # error cancels; τ, dead time and speed: the steps) passed their own checks inside the
        # window, so they stay trusted
        c = fit.cross
        fit.static_reason = (
            f"the sensor disagrees with the fitted map by {c['rms']:.3f} rad RMS (bias {c['bias']:+.3f}) on "
            f"the other stretch it sees, [{c['span'][0]:.2f}, {c['span'][1]:.2f}] rad of command, against "
            f"{c['rms_inside']:.3f} rad inside the window: the network's own error (a gain or offset of its "
            f"reading), not the servo's, would go into the static map (limit {MAX_CROSS_RMS} rad). The "
            "offset and gain are written as the loop's starting point only (static_map_trusted = false: "
            "the loop learns the map online); the dynamics are trusted")


def _calibration(run: _Run, verdicts: dict[str, bool], rig_cfg, sensor, latency: float, camera_latency: float) -> dict:
    """The calibration dict (``controller.calibration.new_calibration``): the trusted joints'
    tables, and each refused joint's reasons and (finite) fitted values."""
    tables, refused = {}, {}
    for name, ok in verdicts.items():
        fit = run.fits.get(name)
        if ok:
            tables[name] = _joint_table(fit)
            continue
        refused[name] = {"reasons": joint_reasons(run.reasons, name)}
        fitted = {k: float(v) for k, v in (fit.values() if fit else {}).items() if math.isfinite(v)}
        if fitted:
            refused[name]["fitted"] = fitted
    model = getattr(sensor, "name", None) or getattr(sensor, "path", None) or type(sensor).__name__
    return new_calibration(tables, rig=rig_cfg.path, model=str(model), vision_latency=latency,
                           camera_latency=camera_latency, untrusted=refused)


def _joint_table(fit: JointFit) -> dict:
    """A trusted joint's table of the calibration file: values, σ and the fit's figures."""
    v = fit.values()
    v["max_speed"] = fit.params.max_speed * abs(fit.params.gain)  # joint side, as controller.plant has it
    if not fit.static_trusted:
        v["static_map_trusted"] = False
    return {**v, "sigma": {k: fit.sigma[k] for k in JOINT_KEYS},
            "fit": {"residual_rms": fit.residual_rms, "chi2_dof": fit.chi2_dof, "frames": fit.frames,
                    "span": list(fit.span)}}


def summary(result: dict, rig_cfg=None) -> dict:
    """The JSON summary of DESIGN.md: ``{"trusted", "warnings", "joints": {joint: {"trusted",
    "reasons", offset, gain, backlash, deadband, tau, dead_time, "sigma": {...},
    "static_map_trusted", ...}}}`` (rad, s). ``trusted``: every joint asked is. Each joint carries
    its own verdict and reasons: a refused joint carries its values as null (no numbers to act on)
    and what the fit found, where it ran, under ``fitted``. A joint whose static map failed the
    cross-check carries its values, ``static_map_trusted: false`` and ``static_map_reason``."""
    joints = {}
    verdicts = result.get("verdicts", {})
    for name in result.get("names", list(result["joints"])):
        fit = result["joints"].get(name)
        ok = bool(verdicts.get(name, result["trusted"]))
        reasons = joint_reasons(result["reasons"], name)
        if fit is None:
            joints[name] = {"trusted": False, "reasons": reasons, **{k: None for k in JOINT_KEYS}, "sigma": None,
                            "frames": 0}
            continue
        d = {"trusted": ok, "reasons": reasons}
        d.update({k: (float(getattr(fit.params, k)) if ok else None) for k in JOINT_KEYS})
        if not ok:
            d["fitted"] = {k: float(getattr(fit.params, k)) for k in JOINT_KEYS}
        d["sigma"] = {k: fit.sigma[k] for k in JOINT_KEYS}
        d["residual_rms"] = fit.residual_rms
        d["frames"] = fit.frames
        d["span"] = list(fit.span)
        d["sigma_cut"] = result.get("sigma_cut", {}).get(name)
        d["cross_check"] = fit.cross
        d["static_map_trusted"] = bool(ok and fit.static_trusted)
        if fit.static_reason:
            d["static_map_reason"] = fit.static_reason
        if rig_cfg is not None:
            jc = rig_cfg.joint(name)
            if jc.servo in ("sim", "emulated"):
                inj = {k: jc.sim_value(k) for k in JOINT_KEYS}
                d["injected"] = inj
                if ok:
                    d["error"] = {k: float(getattr(fit.params, k)) - inj[k] for k in JOINT_KEYS}
        joints[name] = d
    return {"trusted": result["trusted"], "reasons": result["reasons"], "warnings": result.get("warnings", []),
            "notes": result.get("notes", []), "joints": joints, "vision_latency": result["vision_latency"], "compute_p50": result["compute_p50"]}


# --------------------------------------------------------------------------------------------
# The loop with and without the calibration


def loop_comparison(cfg, make_sensor, calib: dict | str, *, targets: int = 10, seed: int = 0,
                    joints: list[str] | None = None, margin: float = 0.1, timeout: float = 4.0) -> dict:
    """The closed loop (``controller.servo_loop.build_loop``) on rig ``cfg`` to the same random
    targets, without and with ``calib``, side by side.

    ``make_sensor(rig)`` gives the sensor for an opened rig (a ``JointSensor`` ignores the rig).
    Targets are drawn per joint in the calibrated command window (``span`` of the calibration,
    ``margin`` rad inside), other joints held at their mid-range. Per target: settling time (the
    last entry of the *true* joint into the loop's tolerance band, s), steady-state error (mean
    |true − target| over the last ``hold`` frames, rad) and whether it was reached.

    Returns ``{"nominal": {...}, "calibrated": {...}, "targets": [...]}`` with per-run medians
    ``settle_s``, ``steady_error``, ``reached``.
    """
    from controller.calibration import load_calibration
    from controller.servo_loop import build_loop
    from rig.assembly import open_rig

    if not isinstance(calib, dict):
        calib = load_calibration(calib)
    names = joints or [n for n in calib["joint"] if n in cfg.joint_names]
    rng = np.random.default_rng(seed)
    mids = {j.name: 0.5 * (j.min + j.max) for j in cfg.joints}
    tgs = []
    for _ in range(targets):
        tg = {}
        for n in cfg.joint_names:
            if n in names:
                j = calib["joint"][n]
                lo, hi = j.get("fit", {}).get("span", [cfg.joint(n).min, cfg.joint(n).max])
                qlo, qhi = sorted((j["offset"] + j["gain"] * lo, j["offset"] + j["gain"] * hi))
                tg[n] = float(rng.uniform(qlo + margin, qhi - margin))
            else:
                tg[n] = mids[n]
        tgs.append(tg)
    out: dict = {"targets": tgs}
    for label, c in (("nominal", None), ("calibrated", calib)):
        per = []
        with open_rig(cfg, seed=seed) as rig:
            sensor = make_sensor(rig)
            # both runs start with the joints parked inside the window, open loop: the way there
            # may cross a stretch the camera cannot see, which is no test of the calibration
            for n in names:
                rig.servos[n].command(float(np.mean(calib["joint"][n].get("fit", {}).get("span", [0.0, 0.0]))))
            rig.clock.sleep(1.5)
            loop = build_loop(rig, sensor, calib=c)
            # start every run from the same place: the first target's neighbourhood
            for tg in tgs:
                res = loop.run(tg, timeout=timeout)
                if res.stopped:
                    loop = build_loop(rig, sensor, calib=c)
                hist = res.history
                row = {"reached": bool(res.reached), "frames": res.frames, "joints": {}}
                for n in names:
                    fig = res.joint_figures(n)
                    tail = [h.truth[n] if h.truth else h.estimate[n] for h in hist[-loop.hold_frames:]]
                    row["joints"][n] = {"settle_s": fig["settle_s"], "error": fig["error"],
                                        "steady_error": float(np.mean(np.abs(np.array(tail) - tg[n]))) if tail else math.nan,
                                        "overshoot": fig["overshoot"]}
                per.append(row)
        settle = np.array([[r["joints"][n]["settle_s"] for n in names] for r in per], float)
        unsettled = ~np.isfinite(settle).all(axis=1)
        # a run that never settled counts as the timeout (a censored time, not a missing one)
        settle = np.where(np.isfinite(settle), settle, timeout).max(axis=1)
        steady = np.array([[r["joints"][n]["steady_error"] for n in names] for r in per], float).max(axis=1)
        out[label] = {"per_target": per, "reached": int(sum(r["reached"] for r in per)),
                      "settle_s": float(np.median(settle)),
                      "steady_error": float(np.nanmedian(steady)) if np.isfinite(steady).any() else math.nan,
                      "unsettled": int(unsettled.sum())}
    return out


# --------------------------------------------------------------------------------------------
# Report


def write_report(result: dict, out: str | Path, summary_dict: dict | None = None) -> list[Path]:
    """Plots (PNG, matplotlib Agg), the raw records (.npz) and ``summary.json`` into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, rec in result["records"].items():
        fit: JointFit = result["joints"][name]
        rec.save(out / f"record_{name}.npz")
        written.append(out / f"record_{name}.npz")
        fig, ax = plt.subplots(2, 2, figsize=(12, 8))
        # time series
        a = ax[0, 0]
        a.plot(rec.t - rec.t[0], rec.y, ".", ms=2, label="sensor")
        tt = np.linspace(rec.t[0], rec.t[-1], 4000)
        if math.isfinite(fit.params.offset):
            tt = tt[tt >= rec.t_cmd[start_index(rec)]]
            a.plot(tt - rec.t[0], model_at(fit.params, rec, tt), "-", lw=0.8, label="fitted model")
        if rec.truth is not None:
            a.plot(rec.t - rec.t[0], rec.truth, "-", lw=0.6, alpha=0.7, label="truth (sim)")
        a.step(rec.t_cmd - rec.t[0], rec.u_cmd, where="post", lw=0.6, color="grey", label="command")
        a.set_xlabel("t (s)")
        a.set_ylabel(f"{name} (rad)")
        a.legend(fontsize=7)
        a.set_title(f"joint {name}: excitation and fit")
        # static map
        a = ax[0, 1]
        u_at = rec.u_cmd[np.clip(np.searchsorted(rec.t_cmd, rec.t, side="right") - 1, 0, None)]
        ph = rec.phase_of_samples()
        sel = ph == "sweep"
        a.scatter(u_at[sel], rec.y[sel], s=3, c=np.gradient(u_at)[sel] if sel.any() else None, cmap="coolwarm")
        uu = np.linspace(*fit.span, 50)
        p = fit.params
        for d, c in ((1, "tab:red"), (-1, "tab:blue")):
            a.plot(uu, p.offset + p.gain * (uu - d * (p.deadband + p.backlash / 2)), c=c, lw=1,
                   label="up" if d > 0 else "down")
        a.set_xlabel("command u (rad)")
        a.set_ylabel("sensor (rad)")
        a.legend(fontsize=7)
        a.set_title(f"static map: offset {p.offset:.3f}, gain {p.gain:.3f}, b {p.backlash:.3f}, d {p.deadband:.3f}")
        # residuals
        a = ax[1, 0]
        if fit.residuals is not None:
            a.plot(rec.t[fit.used] - rec.t[0], fit.residuals, ".", ms=2)
            a.set_title(f"residuals: RMS {fit.residual_rms:.4f} rad, {fit.frames}/{fit.frames_total} frames")
        a.set_xlabel("t (s)")
        a.set_ylabel("rad")
        # bootstrap
        a = ax[1, 1]
        if fit.boot is not None and len(fit.boot) > 1:
            for i, k in enumerate(("tau", "dead_time", "backlash", "deadband")):
                j = PARAMS.index(k)
                a.hist(fit.boot[:, j], bins=12, alpha=0.5, label=f"{k} σ={fit.sigma[k]:.3g}")
            a.legend(fontsize=7)
            a.set_title("bootstrap distributions")
        fig.tight_layout()
        f = out / f"calibration_{name}.png"
        fig.savefig(f, dpi=90)
        plt.close(fig)
        written.append(f)
    for name, pr in result.get("probes", {}).items():
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(pr["u"], pr["y"], "o-", label="median sensor")
        ax2 = ax.twinx()
        ax2.plot(pr["u"], pr["sigma"], "s--", c="tab:orange", label="median σ")
        rec = result["records"].get(name)
        if rec is not None:
            ax.axvspan(*rec.window, alpha=0.15, label="window")
        fit = result["joints"].get(name)
        if fit is not None and math.isfinite(fit.params.offset):
            p = fit.params  # the probe climbs: its levels sit on the fitted map's up branch
            ax.plot(pr["u"], p.offset + p.gain * (pr["u"] - p.deadband - p.backlash / 2), "k:", lw=1,
                    label="fitted map (up)")
            if fit.cross:
                ax.set_title(f"joint {name}: probe; outside the window the sensor misses the map by "
                             f"{fit.cross['rms']:.3f} rad RMS", fontsize=8)
        ax.legend(fontsize=7, loc="lower right")
        ax.set_xlabel("command (rad)")
        ax.set_ylabel("sensor (rad)")
        ax2.set_ylabel("σ (rad)")
        if not ax.get_title():
            ax.set_title(f"joint {name}: probe")
        fig.tight_layout()
        f = out / f"probe_{name}.png"
        fig.savefig(f, dpi=90)
        plt.close(fig)
        written.append(f)
    if summary_dict is not None:
        (out / "summary.json").write_text(json.dumps(summary_dict, indent=1, default=float))
        written.append(out / "summary.json")
    return written
