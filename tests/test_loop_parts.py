"""The loop's parts on their own: the factory (controller.loop_parts), the blind-zone state
(controller.blind) and the cycle timer (controller.cycle_timer). The real sim rig's config, real
plants, the real JointFilter and SimClock; the law's map interface is a small stand-in (below)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from controller.blind import BLIND_SIGMA, FEEDBACK_SIGMA, BlindZones, blind_sigma
from controller.cycle_timer import MonotonicClock, SectionTimer, charge, compute_latency_for
from controller.limits import JointLimits
from controller.loop_parts import (COMPUTE_BUDGET, camera_latency, loop_filter, loop_filter_params, loop_limits,
                                   loop_plants)
from controller.plant import ServoPlant
from estimation import JointFilter
from rig.load import load_rig
from rig.sim.clock import SimClock


def _calib(**b):
    j = {"offset": 0.1, "gain": 1.05, "backlash": 0.1, "deadband": 0.02, "tau": 0.08, "dead_time": 0.02,
         "max_speed": 5.0, **b}
    return {"calibration": {"camera_latency": 0.004, "vision_latency": 0.05}, "joint": {"b": j}}


def test_plants_are_nominal_or_the_calibrated_ideal_servo():
    cfg = load_rig("sim")
    nominal = loop_plants(cfg.joints)
    assert nominal["b"] == ServoPlant.nominal(cfg.joint("b"))
    cal = loop_plants(cfg.joints, _calib())
    assert cal["a"] == nominal["a"]  # not in the calibration: nominal
    b = cal["b"]
    assert (b.offset, b.gain, b.backlash, b.deadband) == (0.0, 1.0, 0.0, 0.0)  # compensated
    assert (b.tau, b.dead_time, b.max_speed) == (0.08, 0.02, 5.0)
    p = loop_filter_params(cal)["b"]
    assert p == {"tau": 0.08, "dead_time": 0.02, "max_speed": 5.0, "deadband": 0.0}


def test_the_loop_filter_runs_the_filter_defaults_and_the_sensor_blind_sigma():
    cfg = load_rig("sim")
    plants = loop_plants(cfg.joints)
    f = loop_filter(["a", "b"], plants)
    d = JointFilter(["a", "b"])
    assert (f.tau_d, f.reset_after, f.wide_sigma, f.wide_inflation) == (d.tau_d, d.reset_after, d.wide_sigma,
                                                                        d.wide_inflation)
    assert f.wide_sigma == BLIND_SIGMA == 0.2 and f.tau_d == 0.2 and f.reset_after == 0.1
    sharp = SimpleNamespace(blind_sigma=0.35)
    assert blind_sigma(sharp) == 0.35 and blind_sigma(object()) == BLIND_SIGMA
    assert loop_filter(["a", "b"], plants, sharp).wide_sigma == 0.35
    assert loop_filter(["a", "b"], plants, sharp, {"wide_sigma": 0.5}).wide_sigma == 0.5  # filter_kw wins
    assert FEEDBACK_SIGMA < BLIND_SIGMA  # feedback needs a sharper reading than "not blind"


def test_camera_latency_prefers_the_calibration_then_the_camera_then_a_frame():
    assert camera_latency(SimpleNamespace(), 30.0) == pytest.approx(1 / 30)
    assert camera_latency(SimpleNamespace(latency=0.002), 30.0) == 0.002
    assert camera_latency(SimpleNamespace(latency=0.002), 30.0, _calib()) == 0.004
    old = {"calibration": {"vision_latency": 0.05}, "joint": {}}  # written before camera_latency existed
    assert camera_latency(SimpleNamespace(latency=0.002), 30.0, old) == 0.05
    assert COMPUTE_BUDGET == 0.015


def test_limits_behind_a_compensation_stay_inside_the_servo_limits():
    cfg = load_rig("sim")
    j = cfg.joint("b")
    c = _calib()
    lim = loop_limits(cfg, loop_plants(cfg.joints, c), c)["b"]
    slack = 0.02 + 0.1 / 2
    assert lim.lo == pytest.approx(max(j.min, 0.1 + 1.05 * (j.min + slack)))
    assert lim.hi == pytest.approx(min(j.max, 0.1 + 1.05 * (j.max - slack)))
    from controller.calibration import CalibrationError

    with pytest.raises(CalibrationError, match="leave no range"):
        loop_limits(cfg, loop_plants(cfg.joints), _calib(offset=100.0))


class _Law:
    """Stand-in for a ``JointLaw``'s map interface: its plant, sigma_max, set_map, integrator."""

    def __init__(self, offset=0.0, gain=1.0):
        self.plant = SimpleNamespace(offset=offset, gain=gain, joint_of_command=lambda u: self.plant.offset
                                     + self.plant.gain * u)
        self.sigma_max, self.x_i, self.maps = FEEDBACK_SIGMA, 0.3, []

    def set_map(self, offset, gain):
        self.maps.append((offset, gain))
        self.plant.offset, self.plant.gain = offset, gain


def test_blind_zone_waypoints_anchor_and_release():
    z = BlindZones({"b": [(-5.0, -3.5)], "x": [(0, 1)]}, ["a", "b"], margin=0.75, frames=4)
    assert set(z.zones) == {"b"}  # zones of joints the loop does not drive are dropped
    lim = JointLimits("b", -5.2, 5.2, 10.0)
    assert z.waypoint("b", 2.0, -4.0, lim) == pytest.approx(-2.75)  # the near edge, margin outside
    assert z.waypoint("b", -4.2, -4.0, lim) is None  # already inside
    assert z.waypoint("b", 2.0, 1.0, lim) is None  # a seen target
    assert z.waypoint("b", 2.0, -4.0, JointLimits("b", -2.0, 5.2, 10.0)) is None  # edge beyond the limit
    # anchor: the mean of the sharp readings against the map at the present command
    for q, s in ((-2.70, 0.02), (-2.72, 0.02), (-2.90, 0.5), (-2.74, 0.02)):
        z.remember(SimpleNamespace(q={"b": q}, sigma={"b": s}))
    law = _Law(offset=0.1)
    assert z.anchor("b", law, None) is None  # no command yet
    d = z.anchor("b", law, -2.8)
    assert d == pytest.approx(-2.72 - (0.1 - 2.8))
    assert law.maps == [(pytest.approx(0.1 + d), 1.0)] and law.x_i == 0.0 and z.anchored == {"b"}
    # within the zone the anchor holds; leaving it, the online map comes back
    maps = {"b": SimpleNamespace(estimate=(0.05, 1.01))}
    z.unanchor({"b": -4.0}, {"b": -4.5}, {"b": law}, maps)
    assert z.anchored == {"b"}
    z.unanchor({"b": -4.0}, {"b": 1.0}, {"b": law}, maps)
    assert z.anchored == set() and law.maps[-1] == (0.05, 1.01)
    with pytest.raises(ValueError, match="anchor_margin"):
        BlindZones({}, ["b"], margin=-1.0)


def test_blind_zone_anchor_refuses_when_too_few_sharp_readings():
    z = BlindZones({"b": [(-5.0, -3.5)]}, ["b"], frames=4)
    for s in (0.5, 0.5, 0.5, 0.02):
        z.remember(SimpleNamespace(q={"b": -2.7}, sigma={"b": s}))
    assert z.anchor("b", _Law(), -2.7) is None and z.anchored == set()


def test_cycle_timer_charges_a_simulated_clock_only():
    sim = SimClock(realtime=False)
    assert compute_latency_for(sim, 0.015) == 0.015 and compute_latency_for(MonotonicClock(), 0.015) == 0.0
    assert compute_latency_for(sim, "measured") == "measured"
    with pytest.raises(ValueError, match="compute_latency"):
        compute_latency_for(sim, -1.0)
    t0 = sim.now()
    charge(sim, 0.015, 0.5)
    charge(sim, "measured", 0.004)
    assert sim.now() - t0 == pytest.approx(0.019)


def test_section_timer_sums_a_frame_into_its_compute():
    tm = SectionTimer()
    for k in range(10):
        tm.add("camera", 0.030)
        tm.add_frame(0.002, 0.0001, 0.0002, 0.001 * (k % 2))
    out = tm.summary()
    assert out["compute"]["p50_ms"] == pytest.approx(2.3 + 0.5, abs=0.51)
    assert out["camera"]["p50_ms"] == pytest.approx(30.0)
    assert out["telemetry_share"] == pytest.approx(5 * 1.0 / (10 * 2.3 + 5 * 1.0))
    assert out["compute_without_telemetry"]["mean_ms"] == pytest.approx(2.3)
    assert math.isfinite(out["sensor"]["p99_ms"])
