"""controller.servo_loop on the simulated rig: the real SimCamera, the real JointSensor with the
shipped ``sim`` model, the real JointFilter, real SimServos, a real .rrd read back. Simulated time.
"""

import math
import os

import numpy as np
import pytest

from controller.limits import TargetError
from controller.servo_loop import build_loop
from rig.assembly import open_rig
from rig.load import load_rig


@pytest.fixture(scope="module")
def sensor():
    from i2j.errors import CheckpointError
    from i2j.sensor import JointSensor

    # I2J_SIM_MODEL: a locally trained sim checkpoint, for a checkout without the shipped weights.
    name = os.environ.get("I2J_SIM_MODEL", "sim")
    try:
        return JointSensor.load(name)
    except CheckpointError as e:
        pytest.skip(f"no sim model to close the loop with: {e}")


def _rig(seed=0, **kw):
    return open_rig(load_rig("sim"), seed=seed, **kw)


def test_loop_reaches_targets_and_its_recording_reads_back(sensor, tmp_path):
    from rig.telemetry import ENTITY_PATHS, Recorder, read_recording

    path = tmp_path / "run.rrd"
    targets = ({"a": 10.6, "b": 2.5}, {"a": 9.9, "b": -2.0})
    results, bias = [], []
    with _rig() as rig, Recorder(path, joints=rig.joints) as rec:
        loop = build_loop(rig, sensor, recorder=rec)
        for t in targets:
            results.append(loop.run(t, timeout=5.0))
            # The sensor's own error at the pose reached (the network's bias there, not the loop's)
            truth = rig.truth()
            ms = [sensor.measure(rig.camera.read()) for _ in range(3)]
            bias.append({n: max(abs(sum(m.q[n] for m in ms) / 3 - truth[n]), 2 * max(m.sigma[n] for m in ms))
                         for n in truth})
        n_loop = loop.frames
    for res, t, b in zip(results, targets, bias):
        s = res.summary()
        assert s["reached"] and not res.stopped, s
        for n, j in s["joints"].items():
            assert j["source"] == "truth"
            assert abs(j["final_estimate"] - t[n]) <= 0.05  # the convergence criterion held
            # the truth is within the tolerance of the target, widened by what the sensor can
            # resolve there (its error at that pose, or 2σ of what it says it cannot tell):
            # no loop on this sensor can do better, and an oscillating or drifting one does worse
            assert abs(j["error"]) <= 0.05 + b[n], (n, j, b[n])
            assert j["overshoot"] < 0.1, (n, j)
            # settle_s is the last entry into the ±0.05 rad band of the truth: there when ended inside
            assert math.isfinite(j["settle_s"]) == (abs(j["error"]) <= 0.05)
    assert sum(r.frames for r in results) == n_loop
    rec_back = read_recording(path)
    assert not rec_back.truncated
    assert set(ENTITY_PATHS) <= set(rec_back.paths), rec_back.paths
    for p in ENTITY_PATHS:
        if p != "events":
            assert len(rec_back[p]) == n_loop, p
    assert rec_back["camera/image"].image(0).shape == (330, 480, 3)
    t = loop.timing()
    assert t["compute"]["p99_ms"] > 0 and 0 < t["telemetry_share"] < 1


def test_target_outside_the_limits_is_refused_before_anything_moves(sensor):
    with _rig() as rig:
        loop = build_loop(rig, sensor)
        goal = rig.servos["b"].goal
        with pytest.raises(TargetError, match=r"outside the joint's limits \[-5.24, 5.24\]"):
            loop.run({"b": 6.0})
        with pytest.raises(TargetError, match="no such joint"):
            loop.run({"c": 0.0})
        assert loop.frames == 0 and rig.servos["b"].goal == goal
    assert TargetError.exit_code == 2


class CloseAfter:
    """The real camera, closed (unplugged) after ``n`` more reads: the next read raises its
    CameraError."""

    def __init__(self, camera, n):
        self.camera, self.n = camera, n

    def read(self):
        if self.n == 0:
            self.camera.close()
        self.n -= 1
        return self.camera.read()


def test_watchdog_holds_the_servos_when_the_camera_is_lost(sensor):
    with _rig() as rig:
        loop = build_loop(rig, sensor)
        loop.run({"b": 1.0}, timeout=1.0)
        n0 = loop.frames
        loop.camera = CloseAfter(rig.camera, 6)  # the camera dies mid-move
        res = loop.run({"b": -3.0}, timeout=3.0)
        assert res.stopped == "camera" and not res.reached
        assert loop.frames - n0 == 6
        b = rig.servos["b"]
        held = loop.command["b"]  # the hold: the encoder's reading when the camera died
        assert -2.5 < held < 0.9  # mid-move, far from the target
        rig.clock.sleep(0.05)  # past the servo's dead time
        assert b.goal == pytest.approx(held, abs=0.006)
        q_stop = b.true_q
        rig.clock.sleep(1.0)
        assert b.true_q == pytest.approx(q_stop, abs=0.05)  # no further motion toward −3
        assert any("camera lost" in e["text"] for e in loop.events)
        with pytest.raises(Exception, match="stopped"):
            loop.run({"b": 0.0})


def test_watchdog_turns_torque_off_when_a_servo_goes_silent(sensor):
    with _rig() as rig:
        loop = build_loop(rig, sensor)
        loop.run({"b": 0.5}, timeout=1.0)
        silent = rig.servos["a"]

        def mute():
            silent.drop = 0.9999  # every try of every transaction is lost: a silent id

        rig.clock.at(rig.clock.now() + 0.1, mute)
        res = loop.run({"b": 3.5}, timeout=3.0)
        assert res.stopped == "servo" and "joint a" in res.stop_text
        b = rig.servos["b"]
        m0 = b.position
        rig.clock.sleep(1.0)
        assert b.position == m0  # torque off: the motor does not move any more
        assert not b._torque
        assert any("torque off" in e["text"] for e in loop.events)


class BlindAfter:
    """The real sensor, whose readings carry no information (σ = ∞) after ``n`` frames: the arm
    out of view. (A wrapper of the real JointSensor, not a replacement.)"""

    def __init__(self, sensor, n):
        self.sensor, self.n, self.joints, self.k = sensor, n, sensor.joints, 0

    def measure(self, frame):
        m = self.sensor.measure(frame)
        self.k += 1
        if self.k > self.n:
            return type(m)(m.t, m.q, {j: math.inf for j in m.q}, m.frame_index, m.latency)
        return m


def test_watchdog_stops_on_a_stale_estimate(sensor):
    with _rig() as rig:
        loop = build_loop(rig, BlindAfter(sensor, 20), stale_after=0.3)
        res = loop.run({"b": -4.0}, timeout=3.0)
        assert res.stopped == "stale" and "stale" in res.stop_text
        # the estimate went stale 0.3 s after the last informative frame; the servo holds there
        assert loop.frames - 20 <= 0.3 * 30 + 2
        b = rig.servos["b"]
        q = b.true_q
        rig.clock.sleep(1.0)
        assert b.true_q == pytest.approx(q, abs=0.05)


def test_the_same_loop_runs_through_a_calibration_file(sensor, tmp_path):
    """The calibration hook: a CALIB.toml (here with the simulated rig's true figures) puts the
    servos behind their compensation and the plants on the fitted lag and dead time."""
    from controller.calibration import CompensatedServo, load_calibration, new_calibration, save_calibration
    from rig.sim.default import DEFAULT_IMPERFECTIONS

    calib = new_calibration({n: dict(v) for n, v in DEFAULT_IMPERFECTIONS.items()}, rig="sim", model="sim",
                            vision_latency=0.0)
    path = save_calibration(calib, tmp_path / "calib.toml")
    with _rig() as rig:
        loop = build_loop(rig, sensor, calib=str(path))
        assert all(isinstance(s, CompensatedServo) for s in loop.servos.values())
        assert {law.plant.source for law in loop.law.joints.values()} == {"calibration"}
        assert loop.law.joints["a"].plant.tau == 0.08
        # the online map starts from the calibration with the calibration's own σ (no σ in this
        # file: the nominal prior), and with σ given it hardly moves from readings that disagree
        assert np.allclose(loop.maps["b"].L0, np.diag([1 / 0.5**2, 1 / 0.15**2]))
        res = loop.run({"a": 10.2, "b": 1.5}, timeout=4.0)
        assert res.reached and not res.stopped
    # the loop's delay is the camera's measured delivery plus the compute budget: the network's
    # wall-clock time in vision_latency (it varies from run to run) does not enter the design
    from controller.loop_parts import COMPUTE_BUDGET

    delays = []
    for vl, cl in ((0.004, 0.002), (0.009, 0.002), (0.009, 0.007)):
        c2 = new_calibration({n: dict(v) for n, v in DEFAULT_IMPERFECTIONS.items()}, rig="sim", model="sim",
                             vision_latency=vl, camera_latency=cl)
        with _rig() as rig:
            loop = build_loop(rig, sensor, calib=load_calibration(save_calibration(c2, tmp_path / "c2.toml")))
            # (the design's delay also holds the servo's own dead time)
            delays.append({n: law.design.loop_delay - law.plant.dead_time for n, law in loop.law.joints.items()})
    assert delays[0] == delays[1]
    assert delays[0]["b"] == pytest.approx(0.002 + COMPUTE_BUDGET)
    assert delays[2]["b"] == pytest.approx(0.007 + COMPUTE_BUDGET)
    # a joint whose static map failed the calibration's cross-check: its map is learnt online from
    # the nominal prior, with the blind-zone anchor, while the other joint keeps its calibrated map
    c3 = new_calibration({n: dict(v) | {"sigma": {k: 0.002 for k in ("offset", "gain")}}
                          for n, v in DEFAULT_IMPERFECTIONS.items()}, rig="sim", model="sim", vision_latency=0.0)
    c3["joint"]["b"]["static_map_trusted"] = False
    with _rig() as rig:
        loop = build_loop(rig, sensor, calib=c3)
        assert loop.anchor_joints == {"b"} and loop.anchor_margin is not None
        assert any("joint b: the calibration's static map failed" in e["text"] for e in loop.events)
        assert np.allclose(loop.maps["b"].L0, np.diag([1 / 0.5**2, 1 / 0.15**2]))
        assert np.allclose(loop.maps["a"].L0, np.diag([1 / 0.002**2, 1 / 0.002**2]))
        zone = loop.blind_zones["b"][0]
        inside = 0.5 * (zone[0] + zone[1]) if all(map(math.isfinite, zone)) else zone[1] - 0.1
        assert loop.waypoint("b", zone[1] + 1.5 if math.isfinite(zone[1]) else zone[0] - 1.5, inside) is not None
        b_from, b_to = (zone[1] + 1.5 if math.isfinite(zone[1]) else zone[0] - 1.5), inside
    c3["joint"]["b"]["static_map_trusted"] = True
    c3["joint"]["a"]["static_map_trusted"] = False
    with _rig() as rig:
        loop = build_loop(rig, sensor, calib=c3)
        assert loop.anchor_joints == {"a"}
        assert loop.waypoint("b", b_from, b_to) is None  # b's calibrated map: no anchor for b
    for n in calib["joint"]:
        calib["joint"][n]["sigma"] = {k: 0.002 for k in ("offset", "gain", "backlash", "deadband", "tau", "dead_time")}
    with _rig() as rig:
        loop = build_loop(rig, sensor, calib=calib)
        assert np.allclose(loop.maps["b"].L0, np.diag([1 / 0.002**2, 1 / 0.002**2]))
        est = loop.maps["b"]
        for _ in range(200):  # 200 resting frames all 0.05 rad off the map
            est.add(1.0, 1.05, 0.03)
        assert abs(est.estimate[0]) + abs(est.estimate[1] - 1.0) < 0.01


def test_a_sharp_sensor_and_an_uncalibrated_plant_do_not_stop_the_loop_stale():
    from controller.demo import demo_targets
    from replay_helpers import MockSensor  # the truth plus noise, blind in the slack: no vision

    cfg = load_rig("sim")
    cfg.camera.width, cfg.camera.height = 96, 66
    outcomes = {}
    for name, kw in (("loop tuning", {}), ("old tuning", {"accel": 1.0, "reset_after": 1.5})):
        with open_rig(cfg, seed=0) as rig:
            loop = build_loop(rig, MockSensor(rig.truth, noise=0.01), filter_kw=kw)
            runs = []
            for tg in demo_targets(cfg, 6, 0):
                r = loop.run(tg, timeout=6.0)
                runs.append((r.stopped, max(abs(v["error"]) for v in r.summary()["joints"].values())))
                if r.stopped:
                    break
            outcomes[name] = runs
    # the nominal plant runs ahead of the servo during a move; with too little process noise the
    # gate rejects the sharp readings for longer than the watchdog's 0.3 s (the tuning before
    # LOOP_FILTER_TUNING's accel 3 and reset_after 0.1 stops on the second target)
    assert [s for s, _ in outcomes["loop tuning"]] == [None] * 6
    assert max(e for _, e in outcomes["loop tuning"]) < 0.05
    assert "stale" in [s for s, _ in outcomes["old tuning"]]


class MockBlindZoneSensor:
    """The truth-reading stand-in (``replay_helpers.MockSensor``: no vision) that also says where
    it is blind, as a slack-trained ``JointSensor`` does (``blind_zones``: b's slack zones)."""

    def __init__(self, truth, **kw):
        from replay_helpers import MockSensor
        from rig.sim.arm import slack_zones

        self._inner = MockSensor(truth, **kw)
        self.joints = self._inner.joints
        self.blind_zones = {"b": slack_zones()["b"]}

    def measure(self, frame):
        return self._inner.measure(frame)


def test_waypoint_rules():
    with _rig() as rig:
        loop = build_loop(rig, MockBlindZoneSensor(rig.truth))
        lo_edge = -3.6 + 0.75  # the lower zone is (-inf, -3.6) (rig.sim.arm), the default margin 0.75
        assert loop.waypoint("b", 2.0, -4.3) == pytest.approx(lo_edge)  # from the seen side: stop at the edge
        assert loop.waypoint("b", -4.0, -4.5) is None  # already in the zone: dead reckoning on
        assert loop.waypoint("b", -3.0, -4.3) is None  # nearer to the zone than the edge: no way back
        assert loop.waypoint("b", 2.0, -2.0) is None  # a seen target
        assert loop.waypoint("b", -2.0, 1.0) == pytest.approx(-0.75)  # the upper zone (0, 1.75) from below
        assert loop.waypoint("b", 4.0, 1.0) == pytest.approx(1.75 + 0.75)  # and from above
        assert loop.waypoint("a", 10.0, 10.5) is None  # a joint without zones
        assert build_loop(rig, MockBlindZoneSensor(rig.truth), anchor_margin=None).waypoint("b", 2.0, -4.3) is None
        with pytest.raises(ValueError, match="anchor_margin"):
            build_loop(rig, MockBlindZoneSensor(rig.truth), anchor_margin=0.0)


def _blind_run(anchor_margin):
    """A fresh loop (nominal map: off by the rig's offset and gain) sent into b's lower slack."""
    with _rig() as rig:
        loop = build_loop(rig, MockBlindZoneSensor(rig.truth, noise=0.01, seed=1), anchor_margin=anchor_margin)
        res = loop.run({"a": 10.6, "b": -4.4}, timeout=8.0)
        tr = rig.truth()
        # then a seen target: the map goes back to its online fit
        offset_anchored = loop.law.joints["b"].plant.offset
        loop.integral_after = loop.law.joints["b"].x_i
        res2 = loop.run({"a": 10.6, "b": 2.0}, timeout=8.0)
        return res, tr, loop, offset_anchored, res2


def test_a_target_the_camera_cannot_see_is_placed_from_the_zone_edge():
    res, tr, loop, offset_anchored, res2 = _blind_run(0.75)
    texts = [e["text"] for e in loop.events]
    assert any("blind zone: via b=-2.850" in t for t in texts), texts
    assert any("static map anchored at -2.850" in t for t in texts), texts
    assert res.reached and not res.stopped
    est = np.array([h.estimate["b"] for h in res.history])
    assert np.abs(est + 2.85).min() < 0.05  # it did stop at the edge on the way
    err = abs(tr["b"] + 4.4)
    assert err < 0.05, err
    # the anchor superseded the integrator, and the last leg into the zone ran on the feed-forward
    # alone: nothing was integrated after it (feedback on the lagging readings before the zone
    # would have been, and then carried into the zone)
    assert loop.integral_after == 0.0
    # without the anchor the same fresh loop places the joint with the nominal map's error
    res_n, tr_n, _loop_n, _o, _r = _blind_run(None)
    assert res_n.reached and abs(tr_n["b"] + 4.4) > err + 0.02, (tr_n["b"], err)
    # back on the seen side the map is the online fit again, not the anchor
    assert res2.reached
    est_map = loop.maps["b"].estimate
    assert loop.law.joints["b"].plant.offset == pytest.approx(est_map[0], abs=1e-9)
    assert offset_anchored != pytest.approx(est_map[0], abs=1e-6)


def test_the_event_log_keeps_the_newest_events_and_counts_every_one():
    from controller.event_log import EVENT_CAP, EventLog

    log = EventLog()
    assert log.cap == EVENT_CAP == 1000
    n = EVENT_CAP + 1500
    for k in range(n):
        log.add(0.1 * k, "warn" if k % 3 == 0 else "info", f"event {k}", "clip" if k % 3 == 0 else "target")
    assert len(log) == EVENT_CAP and log.total == n and log.dropped == n - EVENT_CAP
    assert [e["text"] for e in log[:2]] == ["event 1500", "event 1501"] and log[-1]["text"] == f"event {n - 1}"
    c = log.counts()
    assert c["by_kind"] == {"clip": (n + 2) // 3, "target": n - (n + 2) // 3}
    assert c["by_level"] == {"info": n - (n + 2) // 3, "warn": (n + 2) // 3}
    assert (c["total"], c["kept"], c["dropped"]) == (n, EVENT_CAP, n - EVENT_CAP)
    with pytest.raises(ValueError, match="cap"):
        EventLog(0)


def test_the_loop_caps_its_event_list_while_the_recording_keeps_every_event(sensor, tmp_path):
    from controller.event_log import EventLog
    from rig.telemetry import Recorder, read_recording

    path = tmp_path / "run.rrd"
    targets = ({"a": 10.6, "b": 2.5}, {"a": 9.9, "b": -2.0}, {"a": 10.4, "b": 1.0}, {"a": 10.0, "b": -1.0})
    with _rig() as rig, Recorder(path, joints=rig.joints) as rec:
        loop = build_loop(rig, sensor, recorder=rec)
        loop.events = EventLog(cap=3)  # a small cap, so that a short run passes it
        for t in targets:
            loop.run(t, timeout=5.0)
        log = loop.events
    assert len(log) == 3 and log.total > 3 and log.dropped == log.total - 3
    assert log.by_kind["target"] == len(targets)
    assert sum(log.by_kind.values()) == sum(log.by_level.values()) == log.total
    ev = read_recording(path)["events"]
    # the gate's rejections go to the recording alone (level DEBUG), not to the loop's list
    recorded = [(str(lv), str(tx)) for lv, tx in zip(ev.levels, ev.values) if str(lv).lower() != "debug"]
    assert len(recorded) == log.total  # every event, the dropped ones too
    assert [tx for _lv, tx in recorded[-3:]] == [e["text"] for e in log]


def test_section_timer_keeps_the_newest_samples_within_its_cap():
    """A loop that runs for hours keeps a bounded timing record: the oldest half goes when full,
    the summary is over the newest, and the dropped frames are counted."""
    from controller.cycle_timer import SectionTimer

    t = SectionTimer(max_samples=8)
    for i in range(20):
        t.add("camera", i * 1e-3)
        t.add_frame(i * 1e-3, 0.0, 0.0, 0.0)
    assert len(t.compute) <= 8 and len(t.samples["camera"]) <= 8
    assert t.dropped + len(t.compute) == 20
    assert t.compute[-1] == pytest.approx(19e-3) and t.compute[0] == pytest.approx((20 - len(t.compute)) * 1e-3)
    s = t.summary()
    assert s["compute"]["p50_ms"] > 10 and s["compute"]["mean_ms"] == pytest.approx(np.mean(t.compute) * 1e3)


def test_the_frame_period_is_the_law_sample_time(tmp_path):
    """One source for the frame period: a camera that does not say its rate runs at the rig file's
    ``fps`` (here 20), and the loop's overrun bound is the period the law was designed at."""
    from types import SimpleNamespace

    path = tmp_path / "r20.toml"
    path.write_text('[camera]\nsource = "sim"\nwidth = 480\nheight = 330\nfps = 20\n\n'
                    '[[joint]]\nname = "b"\nservo = "sim"\nmin = -2.5\nmax = 2.5\n')
    with open_rig(load_rig(str(path))) as rig:
        unsaid = SimpleNamespace(read=rig.camera.read, latency=0.0)  # no fps
        loop = build_loop(rig, SimpleNamespace(joints=["b"], measure=None, blind_sigma=None), camera=unsaid)
        assert loop.law.dt == loop.law.joints["b"].design.dt == pytest.approx(1 / 20)
        assert loop.period == loop.law.dt
