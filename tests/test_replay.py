"""Offline replay of recordings made by the real loop: re-estimation, smoothing, the loop re-run
with recording servos, a run killed with SIGKILL, and a recording of another Rerun version."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT
from replay_helpers import record_run

from controller.replay import RecordingServo, replay, write_report
from rig.errors import RecordingError


@pytest.fixture(scope="module")
def run_rrd(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "run.rrd"
    info = record_run(path, targets=3)
    return path, info


def test_replay_of_a_loop_recording(run_rrd, tmp_path):
    path, info = run_rrd
    res = replay(path)
    s = res.summary()
    assert s["truncated"] is False
    assert s["frames"] == info["frames"]
    for n in ("a", "b"):
        j = s["joints"][n]
        assert j["against"] == "truth"
        assert j["rmse_sensor_new"] == pytest.approx(j["rmse_sensor_old"])  # the recorded readings
        # a fresh filter on the same readings and commands: about as good as the live one
        assert j["rmse_new"] <= 1.5 * j["rmse_old"] + 0.02
        assert j["rmse_smoothed"] <= 1.5 * j["rmse_new"] + 0.02
    # the same ServoLoop re-ran on the images: one command per loop step, inside the limits
    tc, qc = res.loop_commands["b"]
    # the first images start the loop (a confirmed first reading), as live; then one command a frame
    assert 1 <= s["loop_start_frames"] <= 5
    # (a frame on which the replayed estimate was stale commands nothing: the live watchdog's case)
    stale = sum("stale" in e for e in res.events)
    assert len(tc) == s["frames"] - s["loop_start_frames"] - stale
    assert np.all((qc >= -5.24) & (qc <= 5.24))
    rec = res.old["command"]["b"]
    k = np.searchsorted(tc, res.t + 1e-3, side="right") - 1
    ok = k >= 0
    # open (its commands move nothing) and started later than live, it still follows the recorded
    # commands: 0.87 on this run with the shipped sim model, 0.9+ with the truth-reading stand-in
    assert np.corrcoef(qc[k[ok]], rec[ok])[0, 1] > 0.8
    assert s["speedup"] > 1.0
    files = write_report(res, tmp_path / "rep")
    assert (tmp_path / "rep" / "replay_b.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "rep" / "summary.json").read_text())["frames"] == s["frames"]
    assert len(files) == 4


def test_replay_with_the_sensor_re_run(run_rrd):
    path, info = run_rrd
    if info["sensor"] != "sim":
        pytest.skip("the shipped sim model is not installed: nothing to re-run")
    res = replay(path, model="sim")
    s = res.summary()
    assert s["model"] == "sim" and s["frames"] == info["frames"]
    for n in ("a", "b"):
        j = s["joints"][n]
        # the same network on the recorded (JPEG-compressed) images reads what it read live
        assert abs(j["rmse_sensor_new"] - j["rmse_sensor_old"]) <= 0.3 * j["rmse_sensor_old"] + 0.02
    d = res.new["sensor"]["b"] - res.old["sensor"]["b"]
    assert np.nanmedian(np.abs(d)) < 0.05


def test_recording_servo_logs_commands():
    from rig.sim.clock import SimClock

    c = SimClock()
    s = RecordingServo("b", c)
    s.command(0.5)
    c.sleep(0.1)
    s.command(-0.25)
    assert s.commands == [(0.0, 0.5), (pytest.approx(0.1), -0.25)]
    assert s.read() is None


def test_replay_of_a_run_killed_with_sigkill(tmp_path):
    path = tmp_path / "killed.rrd"
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{ROOT / 'tests'}")
    p = subprocess.Popen([sys.executable, str(ROOT / "tests" / "replay_helpers.py"), str(path), "0", "--forever", "--mock",
                          "--realtime"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env, cwd=ROOT)
    try:
        # wait until it has run a few targets (the file then holds flushed frames), then kill it hard
        lines = 0
        t0 = time.monotonic()
        while lines < 2 and time.monotonic() - t0 < 60:
            if p.stdout.readline():
                lines += 1
        assert lines >= 2 and p.poll() is None, "the recording run did not get going"
        time.sleep(0.5)
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    assert p.returncode == -signal.SIGKILL
    res = replay(path)
    s = res.summary()
    assert s["truncated"] is True
    assert "cut short" in s["note"]
    assert s["frames"] > 20
    assert s["joints"]["b"]["rmse_new"] < 0.2
    # the command line says so too, and still exits 0
    out = subprocess.run([sys.executable, "-m", "i2j", "replay", str(path), "--json"], capture_output=True, text=True,
                         cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr
    js = json.loads(out.stdout)
    assert js["truncated"] is True and js["frames"] == s["frames"]


def test_a_reading_recorded_without_its_sigma_is_a_gap(tmp_path):
    # a run killed between the two writes of a frame leaves its reading without its σ (CI met
    # this: SIGKILL between sensor/q and sensor/sigma); replay takes it as no information
    from rig.telemetry import Recorder

    path = tmp_path / "half.rrd"
    img = np.zeros((66, 96, 3), np.uint8)
    n = 40
    with Recorder(path, joints=["a", "b"]) as rec:
        for i in range(n):
            t = i / 30.0
            q = {"a": 10.68, "b": -1.0 + 0.01 * i}
            last = i == n - 1
            rec.log_frame(i, t, img, sensor=q, sensor_sigma=None if last else {"a": 0.01, "b": 0.03},
                          command=q, truth=q)
    res = replay(path)
    assert res.summary()["frames"] == n
    assert np.isnan(res.new["sensor"]["b"][-1]) and np.isnan(res.new["sigma"]["b"][-1])
    assert np.isfinite(res.new["sensor"]["b"][:-1]).all()
    assert np.isfinite(res.new["estimate"]["b"][-1])  # the filter went on, predicting over the gap


def test_recording_of_another_rerun_version_is_refused_clearly(run_rrd, tmp_path):
    path, _ = run_rrd
    data = bytearray(path.read_bytes())
    data[5] = (data[5] + 1) % 256  # the minor version in the header
    other = tmp_path / "other.rrd"
    other.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="Rerun"):
        replay(other)
    out = subprocess.run([sys.executable, "-m", "i2j", "replay", str(other)], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2
    assert "rerun-sdk==" in out.stderr or "migrate" in out.stderr


def test_not_a_recording_is_refused(tmp_path):
    bad = tmp_path / "x.rrd"
    bad.write_text("hello")
    with pytest.raises(RecordingError, match="not a Rerun recording"):
        replay(bad)


def _sim_sensor_or_skip(info):
    if info["sensor"] != "sim":
        pytest.skip("the shipped sim model is not installed: nothing to re-run")
    from i2j.sensor import JointSensor

    return JointSensor.load("sim")  # as `i2j replay --model sim` loads it (ONNX Runtime where installed)


def _decode_threads():
    import threading

    return [t for t in threading.enumerate() if t.name.startswith("replay-decode")]


def test_prefetch_gives_the_readings_of_the_sequential_path(run_rrd):
    from controller.replay import BatchedReplayCamera
    from rig.errors import CameraError
    from rig.sim.clock import SimClock
    from rig.telemetry import IMAGE_PATH, read_recording

    path, info = run_rrd
    sens = _sim_sensor_or_skip(info)
    stream = read_recording(path)[IMAGE_PATH]
    got = {}
    for pf, workers in ((False, 1), (True, 1), (True, 2)):
        readings, images = {}, []
        cam = BatchedReplayCamera(stream, SimClock(), ["a", "b"], readings, sensor=sens, batch=8, prefetch=pf,
                                  workers=workers)
        try:
            while True:
                images.append(cam.read().image)
        except CameraError:
            pass
        if pf:
            assert len(_decode_threads()) == workers and cam.prepare_s > 0  # the workers did run
        cam.close()
        assert not _decode_threads()  # close() stopped them
        got[pf, workers] = readings, images
    r0, i0 = got[False, 1]
    assert len(r0) == len(stream) == len(i0)
    assert i0[0].shape == stream.image(0).shape  # the loop sees the decoded full frames
    for key in ((True, 1), (True, 2)):
        r1, i1 = got[key]
        assert r0 == r1, key  # bit for bit: same batches through the same network
        assert all(np.array_equal(a, b) for a, b in zip(i0, i1)), key
    # and the whole replay: readings, filter, smoother and the replayed loop's commands alike
    a, b = (replay(path, model=sens, prefetch=pf) for pf in (False, True))
    assert a.timing["sensor_prefetch"] is False and b.timing["sensor_prefetch"] is True
    for k in ("sensor", "sigma", "estimate", "smoothed"):
        for n in ("a", "b"):
            assert np.array_equal(a.new[k][n], b.new[k][n], equal_nan=True), (k, n)
    for n in ("a", "b"):
        assert all(np.array_equal(u, v) for u, v in zip(a.loop_commands[n], b.loop_commands[n]))


def test_a_frame_that_does_not_decode_is_named_with_or_without_prefetch(run_rrd):
    from controller.replay import BatchedReplayCamera
    from rig.sim.clock import SimClock
    from rig.telemetry import IMAGE_PATH, read_recording

    path, info = run_rrd
    sens = _sim_sensor_or_skip(info)
    stream = read_recording(path)[IMAGE_PATH]
    bad = 11  # in the second batch of 8: the worker meets it while the first is handed out
    stream.values[bad] = b"\xff\xd8 not a jpeg"
    for pf in (False, True):
        cam = BatchedReplayCamera(stream, SimClock(), ["a", "b"], {}, sensor=sens, batch=8, prefetch=pf)
        n = 0
        with pytest.raises(RecordingError, match=rf"row {bad}: the image does not decode \(frame {int(stream.frames[bad])}"):
            while True:
                cam.read()
                n += 1
        assert n == 8  # the first batch's frames came through, as without prefetch
        cam.close()
        assert not _decode_threads()
