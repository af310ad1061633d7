"""Sensorless calibration: the fit on records of known response, the file format and compensation,
the refusal of an untrustworthy calibration, and recovery of injected parameters on the simulated rig."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.calibrate import (ExcitationPlan, ExcitationRecord, choose_window,
                                  design_excitation, fit_joint, fit_static)
from controller.calibration import (CalibrationError, Compensator, compensate, load_calibration, new_calibration,
                                    process_model, save_calibration)
from controller.servo_response import ServoResponse, simulate, static_map
from replay_helpers import MockSensor  # truth + noise: no test of vision

TRUE = ServoResponse(offset=0.1, gain=1.05, backlash=0.12, deadband=0.03, tau=0.08, dead_time=0.02)


def synthetic_record(p: ServoResponse, lo=-1.0, hi=1.0, noise=0.02, seed=0, fps=30.0, plan=None) -> ExcitationRecord:
    """The designed excitation through the model itself, sampled at ``fps`` with white noise: a
    record whose answer is known, to test the fit in isolation (not a stand-in for the rig)."""
    plan = plan or ExcitationPlan(seed=seed)
    t, u, ph = design_excitation(lo, hi, plan, fps)
    te = np.arange(0.0, t[-1] + plan.step_dwell, 1.0 / fps)
    q = simulate(p, t, u, te, p0=u[0], x0=u[0])
    y = q + np.random.default_rng(seed).normal(0, noise, len(q))
    n = len(te)
    return ExcitationRecord("b", t, u, ph, te, y, np.full(n, noise), np.zeros(n), np.zeros(n), q, (lo, hi))


def test_response_model_settles_on_the_documented_static_map():
    p = TRUE
    t = np.array([0.0, 1.0, 2.0])
    u = np.array([0.0, 0.5, 0.2])
    q = simulate(p, t, u, np.array([0.99, 1.99, 2.99]), p0=-0.5, x0=-0.5)
    # approached from below, below, then above
    assert q[0] == pytest.approx(float(static_map(p, 0.0, +1)), abs=1e-6)
    assert q[1] == pytest.approx(float(static_map(p, 0.5, +1)), abs=1e-6)
    assert q[2] == pytest.approx(float(static_map(p, 0.2, -1)), abs=1e-6)


def test_response_model_dead_time_and_speed_limit():
    p = ServoResponse(tau=0.05, dead_time=0.1, max_speed=2.0)
    q = simulate(p, np.array([0.0]), np.array([1.0]), np.array([0.099, 0.2, 0.3]), p0=0.0, x0=0.0)
    assert q[0] == 0.0  # nothing before the dead time
    assert q[1] == pytest.approx(0.2, abs=1e-9)  # 2 rad/s for 0.1 s, far from the goal: speed limited
    assert q[2] == pytest.approx(0.4, abs=1e-9)


def test_fit_recovers_a_known_response_with_stated_uncertainty():
    rec = synthetic_record(TRUE)
    fit = fit_joint(rec, n_boot=12)
    assert fit.trusted, fit.reasons
    got = fit.params
    assert abs(got.offset - TRUE.offset) < 0.02
    assert abs(got.backlash - TRUE.backlash) < 0.2 * TRUE.backlash
    assert abs(got.deadband - TRUE.deadband) < 0.2 * TRUE.deadband
    assert abs(got.tau - TRUE.tau) < 0.15 * TRUE.tau
    assert abs(got.dead_time - TRUE.dead_time) < 0.01
    # the stated σ is of the size of the actual error (within a factor, both ways)
    for k in ("offset", "gain", "tau"):
        assert 0 < fit.sigma[k] < 0.05 * max(1.0, abs(getattr(TRUE, k)))
    assert fit.residual_rms == pytest.approx(0.02, rel=0.25)


def test_static_fit_sees_the_hysteresis():
    st = fit_static(synthetic_record(TRUE, noise=0.005))
    assert st["hysteresis"] == pytest.approx(2 * TRUE.deadband + TRUE.backlash, abs=0.02)
    assert st["gain"] == pytest.approx(TRUE.gain, abs=0.03)


def test_too_little_excitation_is_not_trusted():
    rec = synthetic_record(TRUE, lo=-0.1, hi=0.1, plan=ExcitationPlan(step_sizes=(0.05, 0.08), seed=1))
    fit = fit_joint(rec, n_boot=8)
    assert not fit.trusted
    assert any("too little excitation" in r for r in fit.reasons)


def test_readings_that_do_not_move_are_not_trusted():
    # a joint that hardly moves for the camera (the shipped model read such a joint constant): the
    # model fits it with no residual and no uncertainty, and that says nothing of the servo
    fit = fit_joint(synthetic_record(ServoResponse(offset=10.7, gain=0.001, backlash=0.1, deadband=0.5, tau=0.05),
                                     noise=0.0), n_boot=4)
    assert not fit.trusted and any("does not move in the camera's view" in r for r in fit.reasons), fit.reasons


def test_a_sensor_too_poor_is_not_trusted():
    rec = synthetic_record(TRUE, noise=0.12)
    fit = fit_joint(rec, n_boot=8)
    assert not fit.trusted
    assert any("residual RMS" in r or "uncertain" in r for r in fit.reasons)


def test_window_avoids_where_the_sensor_is_blind():
    u = np.linspace(-3, 3, 25)
    y = np.where(u > 1.0, 1.0, u)  # flat beyond 1: slack
    s = np.where(u > 1.0, 0.4, 0.03)
    lo, hi = choose_window({"u": u, "y": y, "sigma": s}, sigma_max=0.15)
    assert lo == pytest.approx(-3.0) and hi <= 1.0 + 1e-9


def test_choose_window_prefers_the_stretch_nearest_command_zero_once_both_are_long_enough():
    # two stretches the sensor sees, slack between (flat, wide σ) and beyond: [-3, -0.25] and [2, 5]
    u = np.round(np.arange(-5.0, 5.01, 0.25), 2)
    seen = ((u >= -3.0) & (u <= -0.25)) | ((u >= 2.0) & (u <= 5.0))
    y = np.where(u < -3.0, -3.0, np.where((u > -0.25) & (u < 2.0), 0.9, u))
    s = np.where(seen, 0.03, 0.4)
    probe = {"u": u, "y": y, "sigma": s}
    # the longest stretch wins while neither is long enough: [2, 5] is 3 rad, [-3, -0.25] 2.75
    assert choose_window(probe, sigma_max=0.15) == pytest.approx((2.0, 5.0))
    # both longer than the window excited: the one nearer command 0 (the offset's reference)
    assert choose_window(probe, sigma_max=0.15, enough=2.5) == pytest.approx((-3.0, -0.25))
    # a stretch shorter than enough loses to a longer one whatever its place
    assert choose_window(probe, sigma_max=0.15, enough=2.9) == pytest.approx((2.0, 5.0))


def _calib(**kw) -> dict:
    j = {"offset": 0.1, "gain": 1.05, "backlash": 0.12, "deadband": 0.03, "tau": 0.08, "dead_time": 0.02} | kw
    return new_calibration({"b": j | {"sigma": {k: 0.001 for k in j}}}, rig="sim", model="sim", vision_latency=0.01)


def test_calibration_file_round_trip_and_refusals(tmp_path):
    path = save_calibration(_calib(), tmp_path / "c.toml")
    back = load_calibration(path)
    assert back["joint"]["b"]["backlash"] == pytest.approx(0.12)
    assert back["joint"]["b"]["sigma"]["tau"] == pytest.approx(0.001)
    assert back["calibration"]["trusted"] is True
    bad = tmp_path / "bad.toml"
    bad.write_text(path.read_text().replace("tau = 0.08", "tau = -1.0"))
    with pytest.raises(CalibrationError, match="tau"):
        load_calibration(bad)
    bad.write_text(path.read_text().replace("[joint.b]\ntrusted = true", "[joint.b]\ntrusted = false"))
    with pytest.raises(CalibrationError, match="untrusted joint needs reasons"):
        load_calibration(bad)
    bad.write_text(path.read_text().replace("[joint.b]\ntrusted = true", '[joint.b]\ntrusted = false\nreasons = ["x"]'))
    with pytest.raises(CalibrationError, match="not marked trusted for any joint"):
        load_calibration(bad)
    old = path.read_text().replace("format = 2", "format = 1").replace("[joint.b]\ntrusted = true\n", "[joint.b]\n")
    bad.write_text(old.replace("trusted = true", "trusted = false"))  # format 1: one verdict for the file
    with pytest.raises(CalibrationError, match="not marked trusted"):
        load_calibration(bad)
    bad.write_text(path.read_text().replace("vision_latency = ", "vision_latency = -"))
    with pytest.raises(CalibrationError, match="vision_latency"):
        load_calibration(bad)
    with pytest.raises(CalibrationError, match="does not exist"):
        load_calibration(tmp_path / "none.toml")
    c = _calib()
    c["untrusted"], c["joint"] = {"b": {"reasons": ["refused"]}}, {}
    with pytest.raises(CalibrationError, match="trusts no joint"):
        save_calibration(c, tmp_path / "x.toml")
    assert not (tmp_path / "x.toml").exists()


def test_every_joint_carries_its_verdict_and_old_files_still_load(tmp_path):
    c = _calib()
    c["untrusted"] = {"a": {"reasons": ["the fit is too uncertain"], "fitted": {"offset": 0.4, "tau": 0.3}}}
    c["calibration"]["trusted"] = False
    text = save_calibration(c, tmp_path / "c.toml").read_text()
    assert "[joint.a]\ntrusted = false" in text and "[joint.b]\ntrusted = true" in text
    back = load_calibration(tmp_path / "c.toml")
    assert list(back["joint"]) == ["b"] and back["calibration"]["trusted"] is False  # the loop acts on b alone
    assert back["untrusted"]["a"]["reasons"] == ["the fit is too uncertain"]
    assert back["untrusted"]["a"]["fitted"]["tau"] == pytest.approx(0.3)
    assert Compensator(back).command("a", 0.3) == 0.3  # refused: passes through
    # a file of format 1 (one trusted flag for the whole file, none per joint) loads, every joint trusted
    old = text.replace("format = 2", "format = 1").replace("trusted = false\n", "", 1)
    old = old[:old.index("[joint.a]")]
    (tmp_path / "old.toml").write_text(old.replace("[joint.b]\ntrusted = true\n", "[joint.b]\n")
                                       .replace("[calibration]\n", "[calibration]\ntrusted = true\n"))
    back = load_calibration(tmp_path / "old.toml")
    assert list(back["joint"]) == ["b"] and back["untrusted"] == {} and back["joint"]["b"]["tau"] == 0.08
    with pytest.raises(CalibrationError, match="trusts no joint"):
        save_calibration({"calibration": c["calibration"], "joint": {}, "untrusted": c["untrusted"]},
                         tmp_path / "none.toml")
    assert not (tmp_path / "none.toml").exists()


def test_compensation_inverts_the_model():
    c = _calib()
    comp = Compensator(c)
    for target, start in ((0.7, -0.5), (-0.4, 0.7), (0.2, -0.4)):
        comp.command("b", start)
        u = comp.command("b", target)
        d = 1.0 if target > start else -1.0
        assert float(static_map(TRUE, u, d)) == pytest.approx(target, abs=1e-9)
        assert compensate(c, "b", target, d) == pytest.approx(u)
    assert comp.command("a", 0.3) == 0.3  # not calibrated: passes through


def test_process_model_is_a_python_control_system():
    import control

    g = process_model(_calib(), "b")
    assert isinstance(g, control.TransferFunction)
    assert float(control.dcgain(g)) == pytest.approx(1.05, rel=1e-6)
    T = np.linspace(0.0, 0.8, 11)  # 0.08 s apart: T[1] is one time constant
    y = control.step_response(process_model(_calib(dead_time=0.0), "b"), T=T).outputs
    assert y[1] == pytest.approx(1.05 * (1 - math.exp(-1)), rel=1e-3)


# ------------------------------------------------------------------------------------------------
# On the simulated rig: the real SimServo and SimCamera through rig.assembly.open_rig.

INJECTED = {"offset": 0.1, "gain": 1.05, "backlash": 0.15, "deadband": 0.05, "tau": 0.09, "dead_time": 0.03}


def injected_rig(width=96, height=66, **over):
    from rig.rigfile import parse_rig

    b = {"name": "b", "servo": "sim", "min": -5.24, "max": 5.24} | INJECTED | over
    return parse_rig({"camera": {"source": "sim", "width": width, "height": height, "fps": 30},
                      "joint": [{"name": "a", "servo": "sim", "min": 9.4, "max": 11.2}, b]}, "injected.toml")


def test_recovers_injected_parameters_on_the_simulated_rig(tmp_path):
    from controller.calibrate import calibrate, summary
    from rig.assembly import open_rig

    cfg = injected_rig()
    with open_rig(cfg, seed=0) as rig:
        res = calibrate(cfg, MockSensor(rig.truth), joints=["b"], rig=rig, n_boot=12)
    s = summary(res, cfg)
    assert s["trusted"], s["reasons"]
    b = s["joints"]["b"]
    # kept out of the arm's tendon slack (joint b in 0 … 1.75 rad and below −3.6 rad), where the
    # camera cannot see it: the window, mapped to the joint with its hysteresis, lies outside
    hyst = INJECTED["deadband"] + INJECTED["backlash"] / 2
    qlo = INJECTED["offset"] + INJECTED["gain"] * (b["span"][0] - hyst)
    qhi = INJECTED["offset"] + INJECTED["gain"] * (b["span"][1] + hyst)
    assert (qlo >= -3.6 and qhi <= 0.0) or qlo >= 1.75, (qlo, qhi)
    assert abs(b["offset"] - INJECTED["offset"]) < 0.02
    assert abs(b["backlash"] - INJECTED["backlash"]) < 0.2 * INJECTED["backlash"]
    assert abs(b["deadband"] - INJECTED["deadband"]) < 0.2 * INJECTED["deadband"]
    assert abs(b["tau"] - INJECTED["tau"]) < 0.15 * INJECTED["tau"]
    assert abs(b["dead_time"] - INJECTED["dead_time"]) < 0.01
    assert abs(b["gain"] - INJECTED["gain"]) < 0.02
    for k in INJECTED:  # each stated σ is small and not zero
        assert 0 < b["sigma"][k] < 0.02
    path = save_calibration(res["calibration"], tmp_path / "calib.toml")
    assert load_calibration(path)["joint"]["b"]["offset"] == pytest.approx(b["offset"], abs=1e-5)


def test_too_narrow_a_window_on_the_rig_is_refused():
    from controller.calibrate import calibrate, summary
    from rig.assembly import open_rig

    cfg = injected_rig()
    with open_rig(cfg, seed=0) as rig:
        res = calibrate(cfg, MockSensor(rig.truth), joints=["b"], rig=rig, span=(-1.5, -0.7), n_boot=6)
    s = summary(res, cfg)
    assert s["trusted"] is False and res["calibration"] is None
    assert s["joints"]["b"]["offset"] is None  # no numbers to act on
    # 0.8 rad of window, 0.5 after the probe's margins: excited, but the fit is too uncertain
    assert any("uncertain" in r or "need" in r for r in s["reasons"]), s["reasons"]


def test_the_calibrated_loop_settles_faster_with_smaller_steady_error():
    from controller.calibrate import calibrate, loop_comparison
    from rig.assembly import open_rig

    cfg = injected_rig()
    with open_rig(cfg, seed=0) as rig:
        res = calibrate(cfg, MockSensor(rig.truth), joints=["b"], rig=rig, n_boot=4)
    assert res["trusted"], res["reasons"]
    c = loop_comparison(cfg, lambda rig: MockSensor(rig.truth), res["calibration"], targets=5, seed=3)
    nom, cal = c["nominal"], c["calibrated"]
    assert cal["reached"] >= nom["reached"] and cal["reached"] == 5
    assert cal["settle_s"] < nom["settle_s"]
    assert cal["steady_error"] < nom["steady_error"]


def test_command_line_refuses_and_writes_nothing(tmp_path):
    """``i2j calibrate`` with too little room to excite: trusted false, reasons, exit 1, no file."""
    import json
    import subprocess
    import sys

    from conftest import ROOT

    try:
        from i2j.sensor import JointSensor

        JointSensor.load("sim")
    except Exception as e:
        pytest.skip(f"the shipped sim model is not installed ({e})")
    rig = tmp_path / "rig.toml"
    rig.write_text('[camera]\nsource = "sim"\n\n[[joint]]\nname = "a"\nservo = "sim"\nmin = 9.4\nmax = 11.2\n\n'
                   '[[joint]]\nname = "b"\nservo = "sim"\nmin = -5.24\nmax = 5.24\noffset = 0.1\nbacklash = 0.15\n')
    out = tmp_path / "calib.toml"
    r = subprocess.run([sys.executable, "-m", "i2j", "calibrate", "--rig", str(rig), "--model", "sim", "--out", str(out),
                        "--joints", "b", "--span=-1.2:-0.9", "--json", "--report", str(tmp_path / "rep")],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 1, r.stderr
    s = json.loads(r.stdout)
    assert s["trusted"] is False and s["calibration"] is None
    assert any("0.30 rad wide" in x and "too little excitation" in x for x in s["reasons"])
    assert s["joints"]["b"]["offset"] is None
    assert not out.exists()
    assert (tmp_path / "rep" / "summary.json").exists()


class MockBentSensor(MockSensor):
    """The stand-in with a network-like error: on the upper visible stretch of joint b it reads
    the joint with a gain of 0.9 about 2 rad (a smooth error a single window cannot see)."""

    def measure(self, frame):
        m = super().measure(frame)
        b = m.q["b"]
        if b > 1.75:
            m.q["b"] = 2.0 + 0.9 * (b - 2.0) - 0.15
        return m


def test_a_sensor_whose_reading_bends_is_caught_by_the_cross_check(tmp_path):
    from controller.calibrate import calibrate, summary
    from rig.assembly import open_rig

    cfg = injected_rig()
    with open_rig(cfg, seed=0) as rig:
        res = calibrate(cfg, MockBentSensor(rig.truth), joints=["b"], rig=rig, n_boot=6)
    s = summary(res, cfg)
    b = s["joints"]["b"]
    c = b["cross_check"]
    assert c["rms"] > 0.06 > c["rms_inside"]
    # the cross-check decides the static map only: it is written as a starting point, flagged;
    # the dynamics (measured inside the window, where this sensor is right) are trusted
    assert b["static_map_trusted"] is False and "disagrees with the fitted map" in b["static_map_reason"]
    assert any("disagrees with the fitted map" in w for w in s["warnings"]), s["warnings"]
    assert s["trusted"] is True and res["calibration"] is not None
    for k, tol in (("backlash", 0.2), ("deadband", 0.2), ("tau", 0.15)):
        assert abs(b["error"][k]) < tol * INJECTED[k], (k, b["error"][k])
    back = load_calibration(save_calibration(res["calibration"], tmp_path / "c.toml"))
    assert back["joint"]["b"]["static_map_trusted"] is False
    bad = tmp_path / "bad.toml"
    bad.write_text((tmp_path / "c.toml").read_text().replace("static_map_trusted = false", 'static_map_trusted = "no"'))
    with pytest.raises(CalibrationError, match="static_map_trusted"):
        load_calibration(bad)


def test_vision_latency_is_measured_and_kept_out_of_the_dead_time():
    from controller.calibrate import calibrate, summary
    from rig.assembly import open_rig

    cfg = injected_rig()
    with open_rig(cfg, seed=0, camera_kw={"latency": 0.05}) as rig:
        # the stand-in must read the joint as the camera exposed it, not when the frame arrives
        exposed: dict[float, dict] = {}
        state = rig.camera.arm_state

        def at_exposure():
            q = state()
            exposed[round(rig.clock.now(), 9)] = q
            return q

        rig.camera.arm_state = at_exposure
        sensor = MockSensor(rig.truth, at_exposure=lambda t: exposed[round(t, 9)])
        res = calibrate(cfg, sensor, joints=["b"], rig=rig, n_boot=4)
    s = summary(res, cfg)
    assert s["trusted"], s["reasons"]
    assert s["vision_latency"] == pytest.approx(0.05, abs=0.005)  # frames delivered 50 ms late
    # frames carry their exposure time: the servo's own dead time comes out, not the camera's
    assert abs(s["joints"]["b"]["dead_time"] - INJECTED["dead_time"]) < 0.01


def test_a_refused_joint_no_longer_voids_the_others(tmp_path):
    """Joint a cannot be pinned down (a backlash and dead band wider than every excitation step):
    a is refused with its reasons, b is trusted and written, and the loop uses b's calibration
    and a's nominal plant, saying so."""
    from controller.calibrate import calibrate, summary
    from controller.servo_loop import build_loop
    from rig.assembly import open_rig
    from rig.rigfile import parse_rig

    b = {"name": "b", "servo": "sim", "min": -5.24, "max": 5.24} | INJECTED
    a = {"name": "a", "servo": "sim", "min": 9.4, "max": 11.2, "backlash": 1.5, "deadband": 0.6}
    cfg = parse_rig({"camera": {"source": "sim", "width": 96, "height": 66, "fps": 30}, "joint": [a, b]}, "ab.toml")
    with open_rig(cfg, seed=0) as rig:
        res = calibrate(cfg, MockSensor(rig.truth), rig=rig, n_boot=12)
    s = summary(res, cfg)
    assert s["trusted"] is False  # not every joint asked: `i2j calibrate` exits 1
    ja, jb = s["joints"]["a"], s["joints"]["b"]
    assert ja["trusted"] is False and ja["reasons"] and ja["offset"] is None
    assert jb["trusted"] is True and jb["reasons"] == []
    for k in ("backlash", "deadband", "tau"):
        assert abs(jb["error"][k]) < 0.05 * INJECTED[k], (k, jb["error"][k])
    back = load_calibration(save_calibration(res["calibration"], tmp_path / "c.toml"))
    assert list(back["joint"]) == ["b"] and back["untrusted"]["a"]["reasons"] == ja["reasons"]
    with open_rig(cfg, seed=0) as rig:
        loop = build_loop(rig, MockSensor(rig.truth), calib=str(tmp_path / "c.toml"))
        assert type(loop.servos["a"]).__name__ == "SimServo"  # nominal
        assert type(loop.servos["b"]).__name__ == "CompensatedServo"
        assert loop.law.joints["b"].plant.tau == pytest.approx(back["joint"]["b"]["tau"])
        said = [e["text"] for e in loop.events if e["text"].startswith("joint a: the calibration did not trust it")]
        assert len(said) == 1 and "nominal plant" in said[0]
