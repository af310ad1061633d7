"""``i2j bench filter``: the joint filter against the raw sensor on simulated streams with known truth.

The true motion comes from the simulated rig (``rig.sim`` ``SimServo`` on a ``SimClock``): random
targets, moves that run into the speed limit, hidden imperfections (offset, gain, backlash, dead
band, dead time, quantisation). The readings come from :class:`CnnLikeReadings`, a sensor-noise
model that mimics the CNN of ``i2j.sensor`` without running it:

* per-frame σ (the network's own estimate: roughly right, not exactly);
* heavier noise and a large σ where the tendon is slack (joint ``b`` below −3.6 rad, see
  DESIGN.md: no image tells the joint apart there);
* outliers (confidently wrong frames, glare);
* the paper's 200-px occlusion held for one second: a burst of 30 confidently wrong readings;
* latency of one or two frames (a reading reaches the filter after its image time) and dropped frames.

The filter runs as the servo loop runs it: at each frame ``predict(t, last command)``, then
``update`` with whatever readings have arrived (late ones are applied at their image time). It is
given the servo model a calibration would give (the simulated joint's parameters), and, for
comparison, the uncalibrated defaults.

Summary keys: ``rmse_raw``, ``rmse_filtered``, ``ratio`` (during motion, pooled over joints),
``us_per_step`` (CPU time of one predict + update of one joint, late readings' replays
included, in this one-threaded process; ``us_per_step_wall`` is the wall time, which a loaded
shared machine inflates), the occlusion-burst
figures (longest run of frames with |error| > 3σ) and more; ``targets`` says which of issue 5's
targets hold. ``--quick`` runs 20 s of simulated time instead of 300 s (a smoke run).
"""

from __future__ import annotations

import math
import os
import platform
import time
from dataclasses import dataclass, field

import numpy as np

from estimation import JointFilter
from estimation.consistency import summary as chi2_summary
from estimation.smoother import smooth
from rig.rigfile import JointConfig

try:  # the contract's names
    from rig.sim import SimClock, SimServo
except ImportError:  # rig.sim without its package exports yet
    from rig.sim.clock import SimClock
    from rig.sim.servo import SimServo

FPS = 30.0
SLACK_B = (-5.2, -3.6)  # rad: joint b's tendon-slack band (b ≈ −296° … −208° in the photographs)

# The simulated joints' hidden imperfections (joint radians and seconds; rig file SIM_KEYS).
JOINTS = {
    "a": dict(offset=0.04, gain=1.03, backlash=0.02, deadband=0.008, tau=0.06, max_speed=6.2, dead_time=0.02),
    "b": dict(offset=-0.06, gain=0.97, backlash=0.04, deadband=0.01, tau=0.08, max_speed=6.2, dead_time=0.03),
}


def calibrated_params(sim: dict) -> dict:
    """The servo model a calibration would give for a simulated joint, in joint space:
    ``q* = offset + gain · u``, speed limit and dead band scaled by the gain."""
    g = sim["gain"]
    return dict(offset=sim["offset"], gain=g, tau=sim["tau"], dead_time=sim["dead_time"],
                max_speed=abs(g) * sim["max_speed"], deadband=abs(g) * sim["deadband"],
                backlash=abs(g) * sim["backlash"])


@dataclass
class Reading:
    """A reading as ``i2j.sensor.Measurement`` carries it (duck-typed for the filter)."""

    t: float
    q: dict
    sigma: dict
    frame_index: int = 0
    latency: float = 0.0
    kind: dict = field(default_factory=dict)  # per joint: "clean" | "slack" | "outlier" | "occluded"


class CnnLikeReadings:
    """Sensor-noise model of the CNN (rad, s).

    ``base_sigma``: the typical per-frame σ (the paper's MAE is 0.03–0.04 rad);
    ``slack_sigma``: σ in the slack band; ``outlier_p``: probability of a confidently wrong frame
    per joint; ``burst_every``: mean seconds between one-second occlusion bursts;
    ``drop_p``: dropped frames; latency: one or two frames.
    """

    def __init__(self, joints: list[str], rng: np.random.Generator, *, base_sigma=0.04, slack_sigma=0.35,
                 outlier_p=0.02, burst_every=8.0, burst_len=30, drop_p=0.05):
        self.joints = joints
        self.rng = rng
        self.base_sigma, self.slack_sigma = base_sigma, slack_sigma
        self.outlier_p, self.burst_every, self.burst_len, self.drop_p = outlier_p, burst_every, burst_len, drop_p
        self._burst_left = 0
        self._since_burst = 0
        self._burst_value: dict = {}

    def read(self, k: int, t: float, truth: dict) -> Reading | None:
        rng = self.rng
        self._since_burst += 1
        # Bursts are separate events, at least 2 s apart (the paper's occlusion lasts one second).
        if (self._burst_left == 0 and self._since_burst > 2 * FPS
                and rng.random() < 1.0 / ((self.burst_every - 2.0) * FPS)):
            self._burst_left = self.burst_len
            self._since_burst = -self.burst_len
            # An occluded image: the network answers a wrong, steady value, confidently.
            self._burst_value = {n: truth[n] + rng.choice([-1, 1]) * rng.uniform(0.5, 1.2) for n in self.joints}
        occluded = self._burst_left > 0
        self._burst_left = max(0, self._burst_left - 1)
        if rng.random() < self.drop_p:
            return None
        q, sig, kind = {}, {}, {}
        for n in self.joints:
            slack = n == "b" and SLACK_B[0] <= truth[n] <= SLACK_B[1]
            s_true = (self.slack_sigma if slack else self.base_sigma) * math.exp(0.3 * rng.normal())
            s_rep = s_true * math.exp(0.2 * rng.normal())  # the network's σ is about right
            if occluded:
                z, kd = self._burst_value[n] + 0.02 * rng.normal(), "occluded"
                s_rep = self.base_sigma * math.exp(0.2 * rng.normal())
            elif rng.random() < self.outlier_p:
                z, kd = truth[n] + rng.choice([-1, 1]) * rng.uniform(0.3, 1.5), "outlier"
            else:
                z, kd = truth[n] + s_true * rng.normal(), ("slack" if slack else "clean")
            q[n], sig[n], kind[n] = float(z), float(s_rep), kd
        lat_frames = int(rng.integers(1, 3))
        return Reading(t=t, q=q, sigma=sig, frame_index=k, latency=lat_frames / FPS, kind=kind)


@dataclass
class Stream:
    t: np.ndarray            # [N] frame times, s
    truth: np.ndarray        # [N, J] true joint values at the frame times, rad
    u: np.ndarray            # [N, J] goals sent at the frame times, rad
    readings: list           # Reading per frame or None (dropped)
    arrival: list            # per frame: readings arriving then (a list of Reading)
    joints: list


def make_stream(duration: float, seed: int = 0) -> Stream:
    """Simulated truth (SimServo) and CNN-like readings for ``duration`` s at 30 fps."""
    rng = np.random.default_rng(seed)
    clock = SimClock(realtime=False)
    names = list(JOINTS)
    cfgs = [JointConfig(name=n, servo="sim", min=-5.2, max=5.2, sim=dict(JOINTS[n])) for n in names]
    servos = [SimServo(c, clock, seed=seed, initial=0.0) for c in cfgs]
    sensor = CnnLikeReadings(names, rng)
    n = int(duration * FPS)
    t = np.arange(n) / FPS
    truth = np.zeros((n, len(names)))
    u = np.zeros((n, len(names)))
    goal = np.zeros(len(names))
    hold = np.zeros(len(names))
    readings, arrival = [], [[] for _ in range(n)]
    for k in range(n):
        clock.sleep_until(t[k])
        for j, s in enumerate(servos):
            truth[k, j] = s.true_q
            if t[k] >= hold[j]:  # a new random target, held 0.4–2.5 s: moves at the speed limit
                goal[j] = rng.uniform(cfgs[j].min + 0.3, cfgs[j].max - 0.3)
                hold[j] = t[k] + rng.uniform(0.4, 2.5)
            s.command(goal[j])
        u[k] = goal
        r = sensor.read(k, float(t[k]), {nm: truth[k, j] for j, nm in enumerate(names)})
        readings.append(r)
        if r is not None:
            a = k + int(round(r.latency * FPS))
            if a < n:
                arrival[a].append(r)
    return Stream(t=t, truth=truth, u=u, readings=readings, arrival=arrival, joints=names)


#: The filter's settings this bench measures: the filter alone on a synthetic stream, with the
#: settings it had before the loop's tuning became ``JointFilter``'s defaults (a random-walk rate,
#: accel 0.3, a 1.5 s reset, no wide-σ inflation); its figures (docs/estimation.md) are of these.
BENCH_FILTER_TUNING = {"accel": 0.3, "tau_d": math.inf, "reset_after": 1.5, "wide_sigma": math.inf,
                       "wide_inflation": 1.0}


def run_filter(st: Stream, params: dict | None, engine: str = "fast", frames: int | None = None, **kw) -> dict:
    """Run the filter as the loop would; return estimates [N, J], σ [N, J], NIS per reading, time.
    ``kw`` goes to :class:`JointFilter` (tuning, over :data:`BENCH_FILTER_TUNING`)."""
    names = st.joints
    f = JointFilter(names, params, engine=engine, **{**BENCH_FILTER_TUNING, **kw})
    n = len(st.t) if frames is None else min(frames, len(st.t))
    est = np.full((n, len(names)), np.nan)
    sig = np.full((n, len(names)), np.nan)
    raw_use = np.full((n, len(names)), np.nan)
    nis_clean: list[float] = []
    nis_moving: list[bool] = []
    decisions = []  # (kind, accepted) per joint reading
    last = {nm: math.nan for nm in names}
    spent = cpu = 0.0
    perf, proc = time.perf_counter, time.process_time
    for k in range(n):
        u_prev = None if k == 0 else {nm: float(st.u[k - 1, j]) for j, nm in enumerate(names)}
        # Timed per call (the clock reads count against the filter: a conservative figure).
        c0, t0 = proc(), perf()
        f.predict(float(st.t[k]), u_prev)
        spent += perf() - t0
        cpu += proc() - c0
        for r in st.arrival[k]:
            c0, t0 = proc(), perf()
            f.update(r)
            spent += perf() - t0
            cpu += proc() - c0
            for nm in names:
                d = f.last_decision.get(nm)
                decisions.append((r.kind[nm], d in ("accepted", "reset")))
                if r.kind[nm] == "clean" and nm in f.last_nis:
                    nis_clean.append(f.last_nis[nm])
                    j = names.index(nm)
                    kk = r.frame_index
                    nis_moving.append(abs(st.truth[min(kk + 1, len(st.t) - 1), j] - st.truth[kk, j]) * FPS > 0.5)
                last[nm] = r.q[nm]
        q, _, _ = f.state
        s = f.sigma
        for j, nm in enumerate(names):
            est[k, j], sig[k, j], raw_use[k, j] = q[nm], s[nm], last[nm]
    return dict(est=est, sigma=sig, raw_use=raw_use, nis_clean=nis_clean, nis_moving=nis_moving, decisions=decisions,
                spent=spent, cpu=cpu, frames=n, stats=f.stats)


def _longest_run(mask: np.ndarray) -> int:
    best = cur = 0
    for m in mask:
        cur = cur + 1 if m else 0
        best = max(best, cur)
    return best


def _rmse(e: np.ndarray) -> float:
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e * e))) if e.size else math.nan


def evaluate(st: Stream, res: dict) -> dict:
    n = res["frames"]
    names = st.joints
    truth = st.truth[:n]
    speed = np.abs(np.gradient(truth, axis=0)) * FPS
    moving = speed > 0.5  # rad/s
    err_f = res["est"] - truth
    # Raw: every delivered reading against the truth at its own image time.
    raw = np.full((n, len(names)), np.nan)
    raw_sig = np.full((n, len(names)), np.nan)
    kinds = np.full((n, len(names)), "", dtype=object)
    for k, r in enumerate(st.readings[:n]):
        if r is not None:
            for j, nm in enumerate(names):
                raw[k, j], raw_sig[k, j], kinds[k, j] = r.q[nm], r.sigma[nm], r.kind[nm]
    err_r = raw - truth
    err_use = res["raw_use"] - truth
    occluded = np.zeros(n, dtype=bool)
    for k, r in enumerate(st.readings[:n]):
        occluded[k] = r is not None and r.kind[names[0]] == "occluded"
    # Bursts, including dropped frames inside them: span from first to last occluded reading.
    burst_frames = np.zeros(n, dtype=bool)
    idx = np.flatnonzero(occluded)
    if idx.size:
        starts = idx[np.r_[True, np.diff(idx) > 3]]
        ends = idx[np.r_[np.diff(idx) > 3, True]]
        for a, b in zip(starts, ends):
            burst_frames[a:b + 1] = True
    beyond_f = np.abs(err_f) > 3 * res["sigma"]
    beyond_r = np.abs(err_r) > 3 * raw_sig
    window = burst_frames.copy()
    for k in np.flatnonzero(burst_frames):
        window[k:k + 31] = True  # the burst and the second after it (recovery)
    slack = kinds == "slack"
    dec = res["decisions"]

    def rate(kind):
        v = [a for kd, a in dec if kd == kind]
        return (1.0 - float(np.mean(v))) if v else math.nan

    nis = chi2_summary(res["nis_clean"]) if res["nis_clean"] else {}
    coverage = float(np.mean(np.abs(err_f) <= 2 * res["sigma"]))
    out = {
        "rmse_raw": _rmse(err_r[moving]),
        "rmse_filtered": _rmse(err_f[moving]),
        "ratio": _rmse(err_f[moving]) / _rmse(err_r[moving]),
        "rmse_raw_at_use": _rmse(err_use[moving]),
        "rmse_raw_all": _rmse(err_r),
        "rmse_filtered_all": _rmse(err_f),
        "rmse_raw_rest": _rmse(err_r[~moving]),
        "rmse_filtered_rest": _rmse(err_f[~moving]),
        "rmse_raw_slack": _rmse(err_r[slack]),
        "rmse_filtered_slack": _rmse(err_f[slack]),
        "bursts": int(np.sum(np.diff(np.r_[0, burst_frames.astype(int)]) == 1)),
        "burst_longest_beyond_3sigma_filtered": max(_longest_run(beyond_f[window, j]) for j in range(len(names))),
        "burst_longest_beyond_3sigma_raw": max(_longest_run(beyond_r[window, j]) for j in range(len(names))),
        "longest_beyond_3sigma_filtered": max(_longest_run(beyond_f[:, j]) for j in range(len(names))),
        "rmse_filtered_burst": _rmse(err_f[window]),
        "rmse_raw_burst": _rmse(err_r[window]),
        "reject_rate_clean": rate("clean"),
        "reject_rate_outlier": rate("outlier"),
        "reject_rate_occluded": rate("occluded"),
        "resets": res["stats"]["resets"],
        "late_readings": res["stats"]["late"],
        "nis_clean": {k: nis[k] for k in ("n", "mean", "lo", "hi", "inside")} if nis else {},
        "coverage_2sigma": coverage,
        "moving_fraction": float(np.mean(moving)),
    }
    out["joints"] = {nm: {"rmse_raw": _rmse(err_r[moving[:, j], j]), "rmse_filtered": _rmse(err_f[moving[:, j], j])}
                     for j, nm in enumerate(names)}
    return out


def in_order_us(st: Stream, params: dict, engine: str, frames: int) -> float:
    """CPU µs per predict + update per joint with every reading in order (no replays)."""
    names = st.joints
    f = JointFilter(names, params, engine=engine, **BENCH_FILTER_TUNING)
    reps = [r if r is not None else None for r in st.readings[:frames]]
    us = [{nm: float(st.u[k, j]) for j, nm in enumerate(names)} for k in range(frames)]
    t0 = time.process_time()
    for k in range(frames):
        f.predict(float(st.t[k]), us[k - 1] if k else None)
        if reps[k] is not None:
            f.update(reps[k])
    return (time.process_time() - t0) / (frames * len(names)) * 1e6


def smoothed_rmse(st: Stream, params: dict) -> dict:
    ms = [r for r in st.readings if r is not None]
    cmds = [(float(st.t[k]), {nm: float(st.u[k, j]) for j, nm in enumerate(st.joints)}) for k in range(len(st.t))]
    sm = smooth(st.joints, ms, cmds, params, **BENCH_FILTER_TUNING)
    idx = np.rint(sm.t * FPS).astype(int)
    e_s = np.stack([sm.q[nm] - st.truth[idx, j] for j, nm in enumerate(st.joints)], 1)
    e_f = np.stack([sm.q_filtered[nm] - st.truth[idx, j] for j, nm in enumerate(st.joints)], 1)
    return {"rmse_filtered_in_order": _rmse(e_f), "rmse_smoothed": _rmse(e_s)}


def run(duration: float, seed: int = 0) -> dict:
    st = make_stream(duration, seed)
    params = {nm: calibrated_params(JOINTS[nm]) for nm in st.joints}
    res = run_filter(st, params)
    out = evaluate(st, res)
    # CPU time of this process (the shared machine's load does not count), and wall time.
    out["us_per_step"] = res["cpu"] / (res["frames"] * len(st.joints)) * 1e6
    out["us_per_step_wall"] = res["spent"] / (res["frames"] * len(st.joints)) * 1e6
    frames = min(len(st.t), 3000)
    out["us_per_step_in_order"] = min(in_order_us(st, params, "fast", frames) for _ in range(3))
    fp_frames = min(len(st.t), 600)
    out["us_per_step_filterpy"] = in_order_us(st, params, "filterpy", fp_frames)
    unc = evaluate(st, run_filter(st, None))
    out["uncalibrated"] = {k: unc[k] for k in ("rmse_filtered", "ratio", "burst_longest_beyond_3sigma_filtered",
                                               "reject_rate_clean", "resets")}
    # What each safeguard is worth: the same stream without the sensor-bias state, and with the
    # plain gate after rejections.
    out["ablation"] = {}
    for name, kw in (("no_bias_state", dict(bias_sigma=0.0)), ("no_strict_gate", dict(gate_after_reject=0.99))):
        a = evaluate(st, run_filter(st, params, **kw))
        out["ablation"][name] = {k: a[k] for k in ("ratio", "burst_longest_beyond_3sigma_filtered",
                                                   "longest_beyond_3sigma_filtered", "reject_rate_clean")}
    out["offline"] = smoothed_rmse(st, params)
    out["targets"] = {
        "ratio_le_0.5": bool(out["ratio"] <= 0.5),
        "burst_beyond_3sigma_le_5_frames": bool(out["burst_longest_beyond_3sigma_filtered"] <= 5),
        "us_per_step_le_50": bool(out["us_per_step"] <= 50.0),
    }
    out.update(seconds_simulated=duration, frames=len(st.t), seed=seed, fps=FPS,
               machine=f"{platform.machine()}, {os.cpu_count()} CPUs, python {platform.python_version()}",
               load_average_1min=os.getloadavg()[0])
    return out
