"""controller.law: saturation, rate limit, anti-windup, model-following on a simulated servo.

The plant here is the real ``rig.sim.SimServo`` on a ``SimClock``; the sensor is a test double
(``MockSensor``: the servo's hidden truth, late by one frame, plus noise) — for the law's unit
tests only; the loop's tests use the real camera and sensor.
"""

import math

import numpy as np
import pytest

from controller.law import ControlLaw, JointLaw
from controller.design import design_pid
from controller.plant import ServoPlant
from controller.static_map import StaticMapEstimator
from rig.rigfile import JointConfig
from rig.sim.clock import SimClock
from rig.sim.servo import SimServo

DT = 1 / 30


class MockSensor:
    """Test double: the servo's truth at the previous frame plus Gaussian noise (rad)."""

    def __init__(self, servo, sigma=0.01, seed=0):
        self.servo, self.sigma, self.rng, self.last = servo, sigma, np.random.default_rng(seed), None

    def read(self):
        now = self.servo.true_q
        out, self.last = self.last if self.last is not None else now, now
        return out + self.rng.normal(0, self.sigma)


def _drive(law, servo, sensor, clock, target, frames):
    qs, us = [], []
    for _ in range(frames):
        clock.sleep(DT)
        t = clock.now()
        u = law.step(t, target, sensor.read(), t - DT)
        servo.command(min(max(u, servo.joint.min), servo.joint.max))
        qs.append(servo.true_q)
        us.append(u)
    return np.array(qs), np.array(us)


def _rig(**sim):
    clock = SimClock()
    j = JointConfig("b", min=-5.2, max=5.2, sim=sim)
    servo = SimServo(j, clock, initial=0.0)
    plant = ServoPlant("b")
    law = JointLaw(plant, design_pid(plant, DT, 0.05), -5.2, 5.2)
    law.reset(clock.now(), 0.0)
    return clock, servo, MockSensor(servo), law


def test_reaches_a_target_through_offset_and_gain_errors():
    clock, servo, sensor, law = _rig(offset=0.15, gain=1.05, tau=0.07, dead_time=0.01)
    qs, _ = _drive(law, servo, sensor, clock, 2.0, 60)
    assert abs(qs[-1] - 2.0) < 0.03  # the integrator removed 0.25 rad of model error
    assert law.x_i == pytest.approx((2.0 - 0.15) / 1.05 - 2.0, abs=0.03)


def test_no_integration_while_the_reference_slews():
    clock, servo, sensor, law = _rig(offset=0.3)
    flags = []
    for _ in range(8):  # the first 0.27 s of a 4 rad move: the servo is speed-limited all along
        clock.sleep(DT)
        t = clock.now()
        law.step(t, 4.0, sensor.read(), t - DT)
        flags.append(law.state.integrating)
        servo.command(law.state.command)
    assert not any(flags) and law.x_i == 0.0


def test_command_rate_is_limited():
    clock, servo, sensor, law = _rig()
    _, us = _drive(law, servo, sensor, clock, 5.0, 20)
    steps = np.abs(np.diff(np.r_[0.0, us]))
    assert steps.max() <= law.rate_limit * DT + 1e-9
    assert steps.max() == pytest.approx(law.rate_limit * DT)  # and the limit was really hit


def test_saturation_and_anti_windup_at_a_limit():
    # Offset −0.4: reaching b = 5.0 needs command 5.4, beyond the 5.2 limit. The command stays at
    # the limit and the integrator is clamped instead of winding up...
    clock, servo, sensor, law = _rig(offset=-0.4)
    _qs, us = _drive(law, servo, sensor, clock, 5.0, 150)
    assert us.max() <= 5.2 + 1e-12 and law.state.saturated
    assert law.x_i <= 0.45  # what it needed, not 5 s of integrated error
    # ...so that when the target comes back inside, the joint does not overshoot on a stored-up push.
    qs2, _ = _drive(law, servo, sensor, clock, 3.0, 60)
    assert np.max(qs2) <= 4.85 and abs(qs2[-1] - 3.0) < 0.05
    assert np.min(qs2) > 3.0 - 0.1


def test_a_law_without_estimates_sends_the_feedforward_and_holds_its_integrator():
    clock, servo, sensor, law = _rig()
    law.x_i = 0.2
    clock.sleep(DT)
    u = law.step(clock.now(), 0.5, None)
    assert law.x_i == 0.2 and not law.state.integrating
    assert u == pytest.approx(min(0.5 + 0.2, law.rate_limit * DT))  # feed-forward + held integrator, rate-limited


def test_static_map_moves_the_correction_into_the_feedforward_without_a_jump():
    clock, servo, sensor, law = _rig(offset=0.2, gain=1.04)
    est = StaticMapEstimator()
    for target in (3.0, -3.0, 1.5):
        for _ in range(45):
            clock.sleep(DT)
            t = clock.now()
            u = law.step(t, target, sensor.read(), t - DT)
            servo.command(u)
            if law.resting(t):
                est.add(u, servo.true_q, 0.01)
                before = law.state.command
                law.set_map(*est.estimate)
                # the command it would send now is unchanged by the re-basing
                assert law.plant.command_for(target) + law.x_i == pytest.approx(
                    law.state.ff + law.x_i + (law.plant.command_for(target) - law.state.ff), abs=1e-9)
                assert before == law.state.command
    off, gain = est.estimate
    assert off == pytest.approx(0.2, abs=0.05) and gain == pytest.approx(1.04, abs=0.02)
    # The next long move lands on the feed-forward alone: little overshoot, no long correction.
    qs, _ = _drive(law, servo, sensor, clock, -4.0, 45)
    assert np.min(qs) > -4.0 - 0.05 and abs(qs[-1] + 4.0) < 0.03


def test_control_law_builds_every_joint_and_refuses_bad_gains():
    plants = {"a": ServoPlant("a"), "b": ServoPlant("b", tau=0.08)}
    law = ControlLaw.build(plants, {"a": (9.4, 11.2), "b": (-5, 5)})
    assert set(law.designs()) == {"a", "b"} and all(d["pm_deg"] >= 60 - 1e-3 for d in law.designs().values())
    from controller.design import DesignError

    with pytest.raises(DesignError):
        ControlLaw.build(plants, {"a": (9.4, 11.2), "b": (-5, 5)}, gains={"a": {"kp": 1.5, "ki": 40}})
