"""controller.reading_error and the soak's verdict on a missed target (controller.bench_soak.miss_cause):
the shipped ``sim`` model on pictures the simulated camera takes at known true poses."""

import math

import numpy as np
import pytest

from controller.bench_soak import BLIND, SENSOR, STACK, TIMED_OUT, TOL, miss_cause
from controller.reading_error import in_blind_zone, reading_error, reading_error_map
from controller.servo_loop import LoopResult
from rig.assembly import open_rig
from rig.load import load_rig


@pytest.fixture(scope="module")
def sensor():
    from i2j.sensor import JointSensor

    return JointSensor.load("sim")


def test_the_reading_error_is_the_sensors_reading_of_the_cameras_own_picture(sensor):
    with open_rig(load_rig("sim")) as rig:
        truth = rig.truth()
        frame = rig.camera.read()  # the arm at rest: this frame is the picture at the truth
        m = sensor.measure(frame)
        e = reading_error(sensor, rig.camera, truth)
    assert set(e) == set(truth)
    for n in truth:
        assert e[n]["error"] == pytest.approx(m.q[n] - truth[n], abs=1e-9)
        assert e[n]["sigma"] == pytest.approx(m.sigma[n], abs=1e-9)


def test_the_map_splits_the_grid_by_the_sensors_blind_zones(sensor):
    grid = {"a": np.array([10.2, 10.6]), "b": np.array([-4.4, -2.0, 0.8, 3.0, 4.5])}
    with open_rig(load_rig("sim")) as rig:
        out = reading_error_map(sensor, rig.camera, grid, batch=4)
        one = reading_error(sensor, rig.camera, {"a": 10.6, "b": 3.0})
    assert out["points"] == 10
    blind = [in_blind_zone(sensor, "b", q) for q in grid["b"]]
    assert blind == [True, False, True, False, False]  # b's slack zones: below -3.6 and 0 ... 1.75
    jb = out["joints"]["b"]
    assert (jb["seen"]["points"], jb["blind"]["points"]) == (6, 4)
    err = out["errors"]["b"]
    k = next(i for i, p in enumerate(out["poses"]) if tuple(p) == (10.6, 3.0))
    assert err[k] == pytest.approx(one["b"]["error"], abs=1e-9)  # batched as read alone
    assert jb["all"]["share_over_tol"] == pytest.approx(np.mean(np.abs(err) > 0.05))
    assert jb["all"]["max_abs_error"] == pytest.approx(np.abs(err).max())


def _result(targets, reached=True):
    return LoopResult(reached, 10, dict(targets), dict(targets), 0.0, 1.0)


def test_a_missed_target_is_put_down_to_its_cause(sensor):
    with open_rig(load_rig("sim")) as rig:
        cam = rig.camera
        assert miss_cause(sensor, cam, _result({"a": 10.6, "b": 3.0}, reached=False), rig.truth())["ended"] == TIMED_OUT
        # seen: off by less than the tolerance plus the sensor's own error there → the sensor's
        truth = {"a": 10.6, "b": 3.0}
        e = reading_error(sensor, cam, truth)["b"]["error"]
        near = {"a": 10.6, "b": 3.0 + TOL + 0.5 * abs(e)}
        out = miss_cause(sensor, cam, _result(near), truth)
        assert out["ended"] == SENSOR and out["reading_error"]["b"]["error"] == pytest.approx(e)
        s = out["reading_error"]["b"]["sigma"]
        assert out["reading_error"]["b"]["within_2sigma"] == (abs(e) <= 2 * s)
        # seen, but further off than the sensor's error explains → the stack's
        far = {"a": 10.6, "b": 3.0 + TOL + abs(e) + 0.02}
        assert miss_cause(sensor, cam, _result(far), truth)["ended"] == STACK
        # the target in b's blind zone (dead reckoned), whatever the reading there
        blind = {"a": 10.6, "b": 0.8}
        assert miss_cause(sensor, cam, _result(blind), {"a": 10.6, "b": 0.8 + TOL + 0.01})["ended"] == BLIND
        # no truth to render: nothing explains the miss
        assert miss_cause(sensor, object(), _result(near), truth)["ended"] == STACK
    assert math.isfinite(e)
