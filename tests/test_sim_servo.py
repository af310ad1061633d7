"""Each hidden imperfection of the simulated servo shows up as documented in rig/sim/servo.py."""

import math

import pytest

from rig.errors import ServoError
from rig.rigfile import JointConfig
from rig.sim import SimClock, SimServo

STEP = 0.005113


def servo(initial=0.0, clock=None, **sim):
    base = {"tau": 0.05, "max_speed": 6.2}
    base.update(sim)
    j = JointConfig(name="b", servo="sim", min=-5.0, max=5.0, rad_per_tick=STEP, sim=base)
    clock = clock or SimClock()
    return SimServo(j, clock, initial=initial, drop=sim.get("drop")), clock


def settle(s, clock, q, t=2.0):
    s.command(q)
    clock.sleep(t)
    return s.true_q


def test_ideal_servo_reaches_the_goal_within_a_tick():
    s, c = servo()
    assert abs(settle(s, c, 1.0) - 1.0) <= STEP / 2 + 1e-12
    assert abs(s.read() - 1.0) <= STEP


def test_offset_and_gain():
    s, c = servo(offset=0.1, gain=1.05)
    for q in (-2.0, 1.0, 3.0):
        qq = STEP * round(q / STEP)
        assert settle(s, c, q) == pytest.approx(0.1 + 1.05 * qq, abs=1e-9)
        assert s.read() == pytest.approx(qq, abs=1e-9)      # the encoder does not see offset or gain


def test_backlash_depends_on_the_direction_of_approach():
    s, c = servo(backlash=0.08)
    settle(s, c, -1.0)
    from_below = settle(s, c, 1.0)
    settle(s, c, 3.0)
    from_above = settle(s, c, 1.0)
    assert from_above - from_below == pytest.approx(0.08, abs=1e-9)
    assert s.read() == pytest.approx(STEP * round(1.0 / STEP), abs=1e-9)


def test_deadband_ignores_small_commands():
    s, c = servo(deadband=0.03)
    start = s.read()
    settle(s, c, 0.02)
    assert s.read() == start                                 # inside the dead band: does not move
    settle(s, c, 0.5)
    assert s.position == pytest.approx(STEP * round(0.5 / STEP) - 0.03, abs=1e-9)   # stops at the band's edge


def test_time_constant():
    s, c = servo(tau=0.2)
    s.command(0.4)                                           # 0.4 < tau * max_speed: pure first-order lag
    c.sleep(0.2)
    q = STEP * round(0.4 / STEP)
    assert s.position == pytest.approx(q * (1 - math.exp(-1)), rel=1e-6)


def test_speed_limit():
    s, c = servo(tau=0.02, max_speed=6.2)
    s.command(4.0)
    c.sleep(0.25)
    assert s.position == pytest.approx(6.2 * 0.25, rel=1e-6)  # a ramp at 6.2 rad/s, no faster
    c.sleep(1.0)
    assert s.position == pytest.approx(STEP * round(4.0 / STEP), abs=1e-6)


def test_dead_time():
    s, c = servo(dead_time=0.1)
    s.command(1.0)
    c.sleep(0.099)
    assert s.position == 0.0
    c.sleep(0.05)
    assert s.position > 0.0


def test_quantisation_of_goal_and_encoder():
    s, c = servo()
    settle(s, c, 0.123)
    r = s.read()
    assert r / STEP == pytest.approx(round(r / STEP), abs=1e-9)
    assert abs(r - 0.123) <= STEP / 2 + 1e-12
    assert s.goal == pytest.approx(STEP * round(0.123 / STEP))


def test_dropped_replies():
    s, c = servo(drop=0.5)
    failures = 0
    for _ in range(400):
        try:
            s.read()
        except ServoError as e:
            assert "no status reply" in str(e)
            failures += 1
    # Three tries each: a read fails when all three replies are lost, p = 0.125.
    assert 25 <= failures <= 80 and s.stats["dropped"] > 300
    quiet, _ = servo(drop=0.0)
    for _ in range(100):
        quiet.read()
    assert quiet.stats["dropped"] == 0


def test_stall_freezes_motion_then_releases():
    s, c = servo()
    s.stall(0.5)
    s.command(2.0)
    c.sleep(0.4)
    assert s.stalled() and s.position == 0.0 and s.read_state()["load"] == 1.0
    c.sleep(1.5)
    assert not s.stalled() and s.position == pytest.approx(STEP * round(2.0 / STEP), abs=1e-6)


def test_limits_encoderless_and_torque():
    s, c = servo()
    with pytest.raises(ServoError, match="outside its limits"):
        s.command(6.0)
    with pytest.raises(ServoError, match="not a finite"):
        s.command(float("nan"))
    j = JointConfig(name="b", servo="sim", min=-1, max=1)
    blind = SimServo(j, c, encoder=False)
    assert blind.read() is None
    s.command(3.0)
    c.sleep(0.1)
    s.torque(False)                                          # torque off mid-move: it stops there
    stopped = s.position
    c.sleep(1.0)
    assert 0 < stopped < 3.0 and s.position == stopped and s.read_state()["q_dot"] == 0.0
    s.command(-1.0)                                          # a goal turns torque on again
    c.sleep(0.05)
    assert s.read_state()["q_dot"] < 0
    c.sleep(2.0)
    assert s.position == pytest.approx(STEP * round(-1.0 / STEP), abs=1e-6)
    s.close()
    with pytest.raises(ServoError, match="closed"):
        s.read()


def test_state_advances_lazily_with_the_clock():
    c = SimClock()
    s, _ = servo(clock=c, tau=0.1)
    s.command(1.0)
    c.sleep_until(10.0)                                      # nobody looked for 10 s of simulated time
    assert s.true_q == pytest.approx(STEP * round(1.0 / STEP), abs=1e-9)
