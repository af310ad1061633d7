"""controller.plant and controller.design: the exact discrete plant, margins after discretisation."""

import math

import control
import numpy as np
import pytest

from controller.design import GM_MIN_DB, PM_MIN_DEG, DesignError, design_pid, evaluate
from controller.plant import NominalServo, ServoPlant

DT = 1 / 30


@pytest.mark.parametrize("delay", [0.0, 0.012, 0.05, 0.0733])
def test_discrete_plant_is_the_exact_zoh_of_lag_plus_delay(delay):
    """The step response of P(z) equals the exactly integrated lag + dead time at every sample."""
    p = ServoPlant("a", tau=0.05, dead_time=delay, max_speed=1e6)  # no speed limit: the linear plant
    t = np.arange(25) * DT
    y = control.step_response(p.discrete(DT), T=t).outputs
    m = NominalServo(p)
    m.command(0.0, 1.0)
    ys = np.array([m.advance(tt) for tt in t])
    assert np.max(np.abs(y - ys)) < 1e-9


def test_speed_limited_nominal_servo_ramps_at_max_speed():
    p = ServoPlant("a", tau=0.05, max_speed=6.2)
    m = NominalServo(p)
    m.command(0.0, 3.0)
    assert m.advance(0.2) == pytest.approx(6.2 * 0.2, rel=1e-9)  # still on the ramp
    assert m.advance(3.0) == pytest.approx(3.0, abs=1e-6)
    assert p.min_move_time(3.1) == pytest.approx(0.5)


def test_design_states_margins_after_discretisation_and_meets_its_targets():
    p = ServoPlant("a")
    d = design_pid(p, DT, 0.05)
    s = d.summary()
    assert s["stable"] and s["max_pole"] < 1
    assert s["pm_deg"] >= 60 - 1e-3 and s["gm_db"] >= 10 - 1e-3
    assert s["bounds"] == {"pm_min_deg": PM_MIN_DEG, "gm_min_db": GM_MIN_DB}
    assert d.ki > 0 and d.controller.dt == pytest.approx(DT) and d.loop.dt == pytest.approx(DT)
    # The same gains in continuous time (delay as Padé) promise more phase than the sampled loop
    # has: the hold and the sampling cost phase, which is why the check is on the discrete loop.
    s_ = control.tf("s")
    Lc = (d.kp + d.ki / s_) * p.pade_continuous(0.05)
    _gm, pm_c, *_ = control.stability_margins(Lc)
    assert pm_c > d.pm_deg + 5


def test_a_longer_loop_delay_gets_a_gentler_design():
    p = ServoPlant("a")
    fast, slow = design_pid(p, DT, 0.03), design_pid(p, DT, 0.15)
    assert slow.ki < fast.ki
    assert slow.pm_deg >= 60 - 1e-3


def test_gains_below_the_margin_bounds_are_refused():
    p = ServoPlant("a")
    with pytest.raises(DesignError, match="below the bounds|unstable"):
        design_pid(p, DT, 0.05, kp=0.5, ki=20.0)
    with pytest.raises(DesignError, match="unstable"):
        design_pid(p, DT, 0.05, kp=2.0, ki=60.0)
    ok = design_pid(p, DT, 0.05, kp=0.2, ki=3.0)  # modest gains pass and carry their margins
    assert ok.pm_deg > PM_MIN_DEG and ok.gm_db > GM_MIN_DB
    assert DesignError.exit_code == 2


def test_evaluate_agrees_with_a_hand_built_loop():
    p = ServoPlant("a", tau=0.07, dead_time=0.02)
    d = evaluate(p, DT, 0.03, 0.3, 4.0)
    z = control.tf([1, 0], [1], DT)
    C = 0.3 + 4.0 * DT / (z - 1)  # ZOH of Ki/s is the forward-Euler integrator
    gm, pm, *_ = control.stability_margins(C * p.discrete(DT, 0.03))
    assert d.pm_deg == pytest.approx(pm, abs=0.05)
    assert d.gm_db == pytest.approx(20 * math.log10(gm), abs=0.05)


def test_calibration_dict_builds_the_plant():
    p = ServoPlant("a").calibrated({"offset": 0.1, "gain": 1.05, "tau": 0.08, "dead_time": 0.02, "backlash": 0.01})
    assert (p.offset, p.gain, p.tau, p.dead_time, p.source) == (0.1, 1.05, 0.08, 0.02, "calibration")
    assert p.command_for(p.joint_of_command(0.7)) == pytest.approx(0.7)
    with pytest.raises(ValueError, match="unknown key"):
        ServoPlant("a").calibrated({"tua": 0.1})
    with pytest.raises(ValueError, match="tau"):
        ServoPlant("a", tau=0.0)
