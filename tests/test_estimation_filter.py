"""JointFilter against closed-form answers, its own filterpy engine, gating rates, late and
missing readings, and refusal of bad input."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import dataclass, field

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise

from conftest import ROOT, untuned_filter
from estimation import EstimationError, JointFilter, ServoModel


@dataclass
class Reading:  # duck-typed like i2j.sensor.Measurement
    t: float
    q: dict = field(default_factory=dict)
    sigma: dict = field(default_factory=dict)


def test_static_state_matches_the_weighted_mean():
    # No process noise, no rate: the posterior is the inverse-variance weighted mean.
    rng = np.random.default_rng(1)
    s0 = 2.0
    f = untuned_filter(["a"], sigma0=s0, rate_sigma0=0.0, walk=0.0, accel=0.0, free_accel=0.0, bias_sigma=0.0, init_sigma=0.0,
                    gate=0.999999)
    sig = rng.uniform(0.05, 0.5, 40)
    z = 0.3 + rng.normal(size=40) * sig
    for k in range(40):
        f.update(Reading(t=k * 0.1, q={"a": float(z[k])}, sigma={"a": float(sig[k])}))
    info = 1 / s0**2 + np.sum(1 / sig**2)
    q, _, P = f.state
    assert P["a"][0, 0] == pytest.approx(1 / info, rel=1e-10)
    assert q["a"] == pytest.approx(np.sum(z / sig**2) / info, rel=1e-10)
    assert f.stats["accepted"] == 40 and f.stats["rejected"] == 0


def test_process_noise_is_filterpys_continuous_white_noise_plus_walk():
    f = untuned_filter(["a"], sigma0=1e-9, rate_sigma0=0.0, free_accel=3.0, walk=0.1)
    f.predict(0.0)
    f.predict(0.2)
    _, _, P = f.state
    Q = Q_continuous_white_noise(2, dt=0.2, spectral_density=9.0)
    Q[0, 0] += 0.1**2 * 0.2
    assert np.allclose(P["a"], Q, rtol=1e-9, atol=1e-17)


def _euler(m: ServoModel, q, target, dt, n=20000):
    h = dt / n
    for _ in range(n):
        e = target - q
        if abs(e) <= m.deadband:
            break
        v = (abs(e) - m.deadband) / m.tau
        q += math.copysign(min(v, m.max_speed), e) * h
    return q


@pytest.mark.parametrize("q0,target,dt", [(0.0, 0.1, 0.03), (0.0, 2.0, 0.03), (0.0, 0.5, 0.2),
                                          (1.0, -1.0, 0.5), (0.3, 0.31, 0.1)])
def test_servo_model_is_the_exact_first_order_rate_limited_response(q0, target, dt):
    m = ServoModel(tau=0.05, max_speed=6.2, deadband=0.02)
    qn, E = m.propagate(q0, target, dt)
    assert qn == pytest.approx(_euler(m, q0, target, dt), abs=2e-4)
    # E is ∂q_new/∂q0 (the filter's linearisation); inside the dead band the holding servo's factor.
    if abs(target - q0) <= m.deadband:
        assert qn == q0 and E == pytest.approx(math.exp(-dt / m.tau))
        return
    h = 1e-6
    num = (m.propagate(q0 + h, target, dt)[0] - m.propagate(q0 - h, target, dt)[0]) / (2 * h)
    assert E == pytest.approx(num, abs=1e-5)


def _stream(seed=0, n=300, dead_time=0.04):
    """A commanded move sequence with readings, outliers, dropped frames; truth by the model."""
    rng = np.random.default_rng(seed)
    m = ServoModel(tau=0.08, max_speed=4.0, dead_time=dead_time)
    dt = 1 / 30
    q, u, events, truth = 0.0, 0.0, [], []
    pending = []
    for k in range(n):
        t = k * dt
        if k % 40 == 0:
            u = float(rng.uniform(-2, 2))
        pending.append((t, u))
        # truth: command applied dead_time late (fine steps)
        for s in range(10):
            ts = t + s * dt / 10
            ue = [c for tc, c in pending if tc <= ts - dead_time]
            if ue:
                q, _ = m.propagate(q, m.target(ue[-1]), dt / 10)
        truth.append(q)
        sig = float(rng.uniform(0.03, 0.2))
        z = q + rng.normal() * sig
        if rng.random() < 0.03:
            z += 2.0  # an outlier
        if rng.random() < 0.1:
            events.append((t + dt, u, None))  # dropped frame
        else:
            events.append((t + dt, u, Reading(t=t + dt, q={"a": float(z)}, sigma={"a": sig})))
    return m, events, np.array(truth)


def _run(f: JointFilter, events):
    out = []
    for t, u, r in events:
        f.predict(t, {"a": u})
        if r is not None:
            f.update(r)
        q, qd, P = f.state
        out.append((q["a"], qd["a"], P["a"][0, 0], P["a"][0, 1], P["a"][1, 1]))
    return np.array(out)


def test_fast_engine_agrees_with_filterpys_kalmanfilter():
    m, events, _ = _stream()
    params = {"a": {"tau": m.tau, "max_speed": m.max_speed, "dead_time": m.dead_time}}
    a = _run(untuned_filter(["a"], params), events)
    b = _run(untuned_filter(["a"], params, engine="filterpy"), events)
    assert np.allclose(a, b, rtol=1e-9, atol=1e-12)


def test_commanded_model_tracks_the_truth():
    m, events, truth = _stream()
    params = {"a": {"tau": m.tau, "max_speed": m.max_speed, "dead_time": m.dead_time}}
    f = untuned_filter(["a"], params)
    est = _run(f, events)[:, 0]
    raw = np.array([r.q["a"] if r else np.nan for _, _, r in events])
    ok = np.isfinite(raw)
    # truth[k] is at t_k; the event is at t_{k+1}: compare readings and estimates at the same time
    tr = np.r_[truth[1:], truth[-1]]
    assert np.sqrt(np.mean((est[30:] - tr[30:]) ** 2)) < 0.5 * np.sqrt(np.nanmean((raw[ok] - tr[ok]) ** 2))
    assert f.stats["rejected"] >= 5  # the +2 rad outliers


def test_outliers_rejected_and_consistent_readings_accepted_at_the_designed_rate():
    # Truth follows the filter's own model (a random walk): NIS ~ χ²(1), so a 99 % gate
    # rejects ~1 % of good readings; 10σ outliers are all rejected.
    rng = np.random.default_rng(7)
    walk, dt, n = 0.05, 1 / 30, 4000
    f = untuned_filter(["a"], sigma0=1.0, rate_sigma0=0.0, free_accel=0.0, walk=walk, bias_sigma=0.0, gate=0.99)
    q, good_rej, outl_rej, outl = 0.0, 0, 0, 0
    for k in range(n):
        t = k * dt
        q += rng.normal() * walk * math.sqrt(dt)
        sig = float(rng.uniform(0.02, 0.1))
        bad = k > 100 and k % 50 == 0
        z = q + (10 * sig * rng.choice([-1, 1]) if bad else rng.normal() * sig)
        acc = f.update(Reading(t=t, q={"a": float(z)}, sigma={"a": sig}))
        if bad:
            outl += 1
            outl_rej += not acc
        elif k > 100:
            good_rej += not acc
    good = n - 101 - outl
    assert outl_rej == outl
    assert 0.004 < good_rej / good < 0.018, good_rej / good
    assert f.stats["rejected"] == good_rej + outl_rej + sum(0 for _ in [])  # nothing rejected in warm-up
    assert f.stats["resets"] == 0


def test_late_readings_give_the_same_estimate_as_in_order():
    m, events, _ = _stream(seed=3, n=200)
    params = {"a": {"tau": m.tau, "max_speed": m.max_speed, "dead_time": m.dead_time}}
    ref = untuned_filter(["a"], params)
    ref_out = _run(ref, events)
    late = untuned_filter(["a"], params, history=0.5)
    # Readings arrive 1–3 frames after their image time, and sometimes out of order.
    rng = np.random.default_rng(5)
    queue = []
    for k, (t, u, r) in enumerate(events):
        late.predict(t, {"a": u})
        if r is not None:
            queue.append((k + int(rng.integers(1, 4)), r))
        for item in sorted([x for x in queue if x[0] <= k], key=lambda x: -x[1].t):
            late.update(item[1])  # newest first: out of order on purpose
            queue.remove(item)
    for _, r in queue:
        late.update(r)
    q1, qd1, P1 = ref.state
    q2, qd2, P2 = late.state
    assert q2["a"] == pytest.approx(q1["a"], abs=1e-12)
    assert qd2["a"] == pytest.approx(qd1["a"], abs=1e-10)
    assert np.allclose(P2["a"], P1["a"], rtol=1e-10, atol=1e-15)
    assert late.stats["late"] > 100
    for k in ("accepted", "rejected", "resets"):
        assert late.stats[k] == ref.stats[k]
    assert ref_out.shape == (200, 5)


def test_a_reading_older_than_the_history_is_dropped_and_counted():
    f = untuned_filter(["a"], history=0.2)
    for k in range(30):
        f.predict(k / 30)
    assert f.update(Reading(t=0.1, q={"a": 0.0}, sigma={"a": 0.1})) is False
    assert f.stats["too_late"] == 1 and f.stats["accepted"] == 0


def test_missing_frames_grow_uncertainty_and_staleness():
    f = untuned_filter(["a", "b"], init_sigma=0.0)  # the first reading's σ as it is (see below)
    assert f.staleness(0.0) == math.inf
    f.predict(0.0, {"a": 0.0, "b": 0.0})
    f.update(Reading(t=0.0, q={"a": 0.0, "b": 0.0}, sigma={"a": 0.05, "b": 0.05}))
    sig = [f.sigma["a"]]
    for k in range(1, 300):  # holding still, no readings
        f.predict(k / 30)
        sig.append(f.sigma["a"])
    # Once the holding servo's model has pulled q in (a few tau), σ grows at every frame.
    assert all(b > a for a, b in zip(sig[5:], sig[6:]))
    assert sig[-1] > 1.5 * sig[0]
    # A commanded move without readings: σ rises with the move, never below the last posterior.
    g = untuned_filter(["a"], init_sigma=0.0)
    g.predict(0.0)
    g.update(Reading(t=0.0, q={"a": 0.0}, sigma={"a": 0.05}))
    s0 = g.sigma["a"]
    g.predict(1 / 30, {"a": 2.0})
    peak = 0.0
    for k in range(2, 30):
        g.predict(k / 30)
        assert g.sigma["a"] >= s0
        peak = max(peak, g.sigma["a"])
    assert peak > 2 * s0
    assert f.staleness(299 / 30) == pytest.approx(299 / 30)
    # A reading that informs only b (a's σ = inf, or a missing): a stays stale.
    f.update(Reading(t=299 / 30, q={"a": math.nan, "b": 0.0}, sigma={"a": math.inf, "b": 0.05}))
    f.update(Reading(t=10.0, q={"a": math.nan, "b": 0.0}, sigma={"a": math.nan, "b": 0.05}))  # a gap
    assert f.staleness(10.0, "b") == pytest.approx(0.0)
    assert f.staleness(10.0, "a") == pytest.approx(10.0)
    assert f.staleness(10.0) == pytest.approx(10.0)
    assert f.stats["joints"]["a"]["accepted"] == 1 and f.stats["joints"]["b"]["accepted"] == 3


def test_an_outlier_as_first_reading_does_not_lock_the_filter_out():
    f = untuned_filter(["a"], {"a": {"tau": 0.05}})
    f.predict(0.0, {"a": 0.0})
    assert f.update(Reading(t=0.0, q={"a": 1.5}, sigma={"a": 0.03}))  # wrong, and confident
    assert f.sigma["a"] >= 1.0  # one reading is not confirmed
    for k in range(1, 6):
        f.predict(k / 30)
        assert f.update(Reading(t=k / 30, q={"a": 0.0}, sigma={"a": 0.03}))
    assert abs(f.state[0]["a"]) < 0.05 and f.stats["rejected"] == 0


def test_wide_readings_count_as_one_per_wide_inflation_frames():
    # The same information as the weighted mean, with every reading wider than wide_sigma
    # weighted 1/wide_inflation: a still joint seen in the slack (σ 0.5, always the same wrong
    # 0.6 rad) must not be dragged there by a second of frames; sharp readings are untouched.
    def run(**kw):
        f = untuned_filter(["b"], q0={"b": 0.0}, sigma0=0.1, rate_sigma0=0.0, walk=0.0, accel=0.0, free_accel=0.0,
                        bias_sigma=0.0, init_sigma=0.0, gate=0.999999, **kw)
        for k in range(30):
            f.update(Reading(t=k / 30, q={"b": 0.6}, sigma={"b": 0.5}))
        return f.state[0]["b"]

    plain, wide = run(), run(wide_sigma=0.2, wide_inflation=30.0)
    info = 1 / 0.1**2
    assert plain == pytest.approx(0.6 * (30 / 0.25) / (info + 30 / 0.25), rel=1e-9)
    assert wide == pytest.approx(0.6 * (1 / 0.25) / (info + 1 / 0.25), rel=1e-9)
    assert wide < 0.1 < 0.3 < plain
    f = untuned_filter(["b"], sigma0=2.0, rate_sigma0=0.0, walk=0.0, accel=0.0, free_accel=0.0, bias_sigma=0.0,
                    init_sigma=0.0, wide_sigma=0.2, wide_inflation=30.0)
    f.update(Reading(t=0.0, q={"b": 0.3}, sigma={"b": 0.1}))  # sharp: as without the option
    assert f.state[2]["b"][0, 0] == pytest.approx(1 / (1 / 4 + 1 / 0.01), rel=1e-9)
    for bad in (dict(wide_sigma=0.0), dict(wide_inflation=0.5), dict(wide_inflation=math.inf)):
        with pytest.raises(EstimationError, match="wide_"):
            untuned_filter(["b"], **bad)


def test_occlusion_burst_rejected_then_recovers_and_a_wrong_model_is_given_up():
    params = {"a": {"tau": 0.05}}
    f = untuned_filter(["a"], params)
    rng = np.random.default_rng(2)
    for k in range(120):
        t = k / 30
        f.predict(t, {"a": 1.0})
        burst = 40 <= k < 70  # one second of confident, wrong readings
        z = -1.5 if burst else 1.0 + rng.normal() * 0.05
        acc = f.update(Reading(t=t, q={"a": z}, sigma={"a": 0.05}))
        if burst:
            assert not acc
            assert abs(f.state[0]["a"] - 1.0) < 3 * f.sigma["a"]
    assert f.stats["rejected"] == 30 and f.stats["resets"] == 0
    assert abs(f.state[0]["a"] - 1.0) < 0.05
    # The joint is stuck at 0 whatever the command says: after reset_after s the sensor wins.
    for k in range(120, 220):
        t = k / 30
        f.predict(t, {"a": 1.0})
        f.update(Reading(t=t, q={"a": 0.0}, sigma={"a": 0.05}))
    assert f.stats["resets"] >= 1
    assert abs(f.state[0]["a"]) < 0.3


@pytest.mark.parametrize("reading,match", [
    (Reading(t=0.0, q={"a": math.nan}, sigma={"a": 0.1}), "NaN|nan"),
    (Reading(t=0.0, q={"a": 0.0}, sigma={"a": -0.1}), "must be > 0"),
    (Reading(t=0.0, q={"a": 0.0}, sigma={"a": 0.0}), "must be > 0"),
    (Reading(t=0.0, q={"a": 0.0}, sigma={"a": math.nan}), "NaN"),
    (Reading(t=math.nan, q={"a": 0.0}, sigma={"a": 0.1}), "not finite"),
    (Reading(t=0.0, q={"z": 0.0}, sigma={"z": 0.1}), "unknown joint 'z'"),
])
def test_bad_readings_are_refused_with_a_message(reading, match):
    f = untuned_filter(["a"])
    with pytest.raises(EstimationError, match=match) as e:
        f.update(reading)
    assert e.value.exit_code == 2
    assert f.stats["accepted"] == 0 and f.time is None


def test_time_running_backwards_and_unknown_names_are_refused():
    f = untuned_filter(["a"])
    f.predict(1.0)
    with pytest.raises(EstimationError, match="backwards"):
        f.predict(0.5)
    with pytest.raises(EstimationError, match="unknown joint 'b'"):
        f.predict(2.0, {"b": 0.1})
    with pytest.raises(EstimationError, match="unknown joint"):
        untuned_filter(["a"], {"b": {"tau": 0.1}})
    with pytest.raises(EstimationError, match="unknown parameter"):
        untuned_filter(["a"], {"a": {"tua": 0.1}})
    with pytest.raises(EstimationError, match="tau"):
        untuned_filter(["a"], {"a": {"tau": -1}})
    with pytest.raises(EstimationError, match="not a measurement"):
        f.update(object())


def test_the_package_imports_without_torch_or_opencv():
    code = ("import sys; sys.modules['torch'] = None; sys.modules['cv2'] = None\n"
            "import estimation, estimation.joint_filter, estimation.smoother, estimation.consistency\n"
            "import estimation.servo_model, estimation.errors\n"
            "mods = {m.split('.')[0] for m in sys.modules}\n"
            "assert not {'rig', 'i2j', 'controller'} & mods, mods\n")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)


def test_the_fast_engine_leaves_the_filterpy_cross_check_unloaded():
    """The filterpy engine lives in its own module, loaded only by ``engine="filterpy"``."""
    code = ("import sys; from estimation import JointFilter; f = JointFilter(['a']); f.predict(0.0); "
            "assert 'estimation.filterpy_engine' not in sys.modules; "
            "JointFilter(['a'], engine='filterpy'); assert 'estimation.filterpy_engine' in sys.modules")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)


def test_filterpy_engine_update_matches_the_closed_form():
    """One reading into a known prior through ``FilterpyEngine.update``: the Kalman gain of
    z = q + b, written out."""
    from estimation.filterpy_engine import FilterpyEngine
    from estimation.joint_state import _B, _P00, _P02, _P22, _Q

    s = [0.0] * 12
    s[_P00], s[_P22], s[_P02] = 0.04, 0.01, 0.0
    s[6] = 1.0  # P11 (of d, uncorrelated: untouched by a reading of q + b)
    FilterpyEngine(1).update(0, s, 0.5, 0.05)
    S = 0.04 + 0.01 + 0.05
    assert s[_Q] == pytest.approx(0.04 / S * 0.5, abs=1e-12)
    assert s[_B] == pytest.approx(0.01 / S * 0.5, abs=1e-12)
    assert s[_P00] == pytest.approx(0.04 - 0.04 ** 2 / S, abs=1e-12)
