"""The simulated camera and clock: 30 fps of simulated time, latency, dropped frames, real time."""

import time

import numpy as np
import pytest

from rig.errors import CameraError
from rig.sim import SimArm, SimCamera, SimClock, default_rig, render


def rig(**kw):
    clock = SimClock(realtime=kw.pop("realtime", False))
    arm = SimArm(default_rig(), clock)
    return clock, arm, SimCamera(arm.state, clock, 96, 66, **kw)


def test_read_advances_simulated_time_by_one_frame():
    clock, arm, cam = rig()
    ts = []
    for _ in range(10):
        f = cam.read()
        ts.append(f.t)
        assert clock.now() == pytest.approx(f.t)
    assert np.allclose(np.diff(ts), 1 / 30)
    assert [cam.read().index for _ in range(3)] == [10, 11, 12]


def test_frame_shows_the_arm_at_its_exposure_time():
    clock, arm, cam = rig()
    cam.read()
    arm.servos["b"].command(4.0)
    for _ in range(5):
        f = cam.read()
        q = arm.state()
        assert np.array_equal(f.image, render(q, 96, 66))   # latency 0: the state at the frame's time


def test_latency_delays_delivery_but_keeps_the_rate():
    clock, arm, cam = rig(latency=0.1)
    frames = [cam.read() for _ in range(12)]
    assert clock.now() - frames[-1].t == pytest.approx(0.1)     # delivered 100 ms after exposure
    assert np.allclose(np.diff([f.t for f in frames]), 1 / 30)  # pipelined: still 30 fps
    assert [f.index for f in frames] == list(range(12))


def test_latency_frame_shows_the_past():
    clock, arm, cam = rig(latency=0.2)
    cam.read()
    arm.servos["b"].command(-3.0)             # negative b bends at once (no slack that way)
    f = cam.read()
    # The frame was exposed before the command took effect: it shows the arm where it was.
    assert f.t < clock.now() - 0.19
    assert not np.array_equal(f.image, render(arm.state(), 96, 66))


def test_dropped_frames_skip_indices():
    clock, arm, cam = rig(drop=0.3, seed=4)
    idx = [cam.read().index for _ in range(60)]
    assert idx == sorted(idx) and len(set(idx)) == 60
    assert idx[-1] > 60 + 10 and cam.stats["dropped"] > 10


def test_bad_camera_arguments():
    clock = SimClock()
    for kw, msg in (({"fps": 0}, "fps"), ({"latency": -1}, "latency"), ({"drop": 1.0}, "drop")):
        with pytest.raises(CameraError, match=msg):
            SimCamera(dict, clock, **kw)
    cam = SimCamera(lambda: {"a": 10.0, "b": 0.0}, clock)
    cam.close()
    with pytest.raises(CameraError, match="after close"):
        cam.read()


def test_real_time_clock():
    clock, arm, cam = rig(realtime=True, fps=100)
    t0 = time.monotonic()
    frames = [cam.read() for _ in range(6)]
    wall = time.monotonic() - t0
    assert 0.04 <= wall < 1.0
    assert np.allclose(np.diff([f.t for f in frames]), 0.01)


def test_clock_callbacks_run_in_order_at_their_time():
    c = SimClock()
    seen = []
    c.at(0.3, lambda: seen.append(("b", c.now())))
    c.at(0.1, lambda: seen.append(("a", c.now())))
    c.sleep(0.2)
    assert seen == [("a", 0.1)] and c.now() == 0.2
    c.sleep_until(1.0)
    assert seen == [("a", 0.1), ("b", 0.3)] and c.now() == 1.0
