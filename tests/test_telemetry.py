"""Telemetry: real .rrd files written by Recorder and read back with rerun.chunk.RrdReader."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, make_image
from rig.errors import CameraError, RecordingError
from rig.replay_camera import ReplayCamera
from rig.telemetry import ENTITY_PATHS, Recorder, read_recording

JOINTS = ["a", "b"]


def _write(path: Path, n: int = 12) -> None:
    with Recorder(path) as rec:
        for i in range(n):
            q = {"a": 0.01 * i, "b": -0.02 * i}
            rec.log_frame(i, i / 30, image=make_image(i, 64, 48), sensor=q, sensor_sigma={"a": 0.1, "b": 0.2},
                          estimate=q, estimate_q_dot={"a": 0.3, "b": -0.6}, estimate_sigma={"a": 0.05, "b": 0.06},
                          target={"a": 0.5, "b": -1.0}, command=q, servo={"a": 0.01 * i, "b": None}, truth=q)
            if i == 5:
                rec.event("gate rejected b", "warn")


def test_every_entity_path_written_and_read_back(tmp_path):
    p = tmp_path / "run.rrd"
    _write(p, 12)
    r = read_recording(p)
    assert not r.truncated
    assert set(ENTITY_PATHS) <= set(r.paths)
    for path in ENTITY_PATHS:
        if path != "events":
            assert len(r[path]) == 12, path
            assert list(r[path].frames) == list(range(12))
    assert r["estimate/q"].names == JOINTS
    np.testing.assert_allclose(r["estimate/q"].joint("b"), -0.02 * np.arange(12))
    np.testing.assert_allclose(r["sensor/q"].times, np.arange(12) / 30, atol=1e-9)
    assert np.isnan(r["servo/q"].joint("b")).all() and r["servo/q"].joint("a")[3] == pytest.approx(0.03)
    assert r["events"].values == ["gate rejected b"] and r["events"].levels == ["WARN"]
    assert list(r["events"].frames) == [5]
    img = r["camera/image"].image(3)
    assert img.shape == (48, 64, 3)
    # JPEG at quality 80 of random noise: loose, but colour order must be kept (BGR in, BGR out).
    assert abs(float(img.astype(float).mean()) - float(make_image(3, 64, 48).mean())) < 8


def test_colour_order_survives(tmp_path):
    p = tmp_path / "blue.rrd"
    blue = np.zeros((32, 32, 3), np.uint8)
    blue[..., 0] = 255  # pure blue in BGR
    with Recorder(p, jpeg_quality=95) as rec:
        rec.log_frame(0, 0.0, image=blue)
    img = read_recording(p)["camera/image"].image(0)
    assert img[..., 0].mean() > 240 and img[..., 2].mean() < 15


def test_replay_camera_yields_frames_then_camera_error(tmp_path):
    p = tmp_path / "run.rrd"
    _write(p, 6)
    cam = ReplayCamera(p)
    frames = [cam.read() for _ in range(6)]
    assert [f.index for f in frames] == list(range(6))
    assert frames[2].t == pytest.approx(2 / 30) and frames[2].image.shape == (48, 64, 3)
    with pytest.raises(CameraError, match="end of recording"):
        cam.read()


_CHILD = """
import sys, time
sys.path.insert(0, {root!r})
import numpy as np
from rig.telemetry import Recorder
rec = Recorder(sys.argv[1])
i = 0
while True:
    rec.log_frame(i, i / 30, image=np.full((48, 64, 3), i % 255, np.uint8), estimate={{"a": i * 0.01}},
                  target={{"a": 1.0}})
    i += 1
    if i == 40:
        print("ready", flush=True)
    time.sleep(0.0005)
"""


def _run_and_signal(tmp_path: Path, sig: int) -> Path:
    p = tmp_path / f"killed{sig}.rrd"
    child = subprocess.Popen([sys.executable, "-c", _CHILD.format(root=str(ROOT)), str(p)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready", child.stderr.read()
        time.sleep(0.5)
        child.send_signal(sig)
        # communicate, not wait: the child's stderr must be drained, or a full pipe blocks it
        _out, err = child.communicate(timeout=60)
        assert sig == signal.SIGKILL or "Traceback" not in err or "KeyboardInterrupt" in err, err[-2000:]
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    return p


def test_sigkill_leaves_a_truncated_file_read_as_far_as_it_goes(tmp_path):
    p = _run_and_signal(tmp_path, signal.SIGKILL)
    r = read_recording(p)
    assert r.truncated
    n = len(r["estimate/q"])
    assert n >= 40
    assert list(r["estimate/q"].frames) == list(range(n))
    # A kill can land anywhere: cut the file mid-message too and read what comes before.
    data = p.read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[: len(data) * 2 // 3 + 5])
    r2 = read_recording(cut)
    assert r2.truncated and 0 < len(r2["estimate/q"]) <= n


def test_sigterm_closes_cleanly_with_footer(tmp_path):
    p = _run_and_signal(tmp_path, signal.SIGTERM)
    r = read_recording(p)
    assert not r.truncated
    assert len(r["estimate/q"]) == len(r["target/q"]) == len(r["camera/image"]) >= 40


def test_sigint_closes_cleanly_with_footer(tmp_path):
    p = _run_and_signal(tmp_path, signal.SIGINT)
    r = read_recording(p)
    assert not r.truncated
    assert len(r["estimate/q"]) == len(r["target/q"]) == len(r["camera/image"]) >= 40


def test_not_an_rrd_refused(tmp_path):
    p = tmp_path / "notes.rrd"
    p.write_text("these are not the frames you are looking for")
    with pytest.raises(RecordingError, match="not a Rerun recording"):
        read_recording(p)
    empty = tmp_path / "empty.rrd"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="is empty"):
        read_recording(empty)
    with pytest.raises(RecordingError, match="does not exist"):
        read_recording(tmp_path / "nothing.rrd")


def test_other_rerun_version_refused(tmp_path):
    p = tmp_path / "run.rrd"
    _write(p, 2)
    data = bytearray(p.read_bytes())
    data[5] = 0x20  # header version 0.41 -> 0.32
    old = tmp_path / "old.rrd"
    old.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=r"written by Rerun 0\.32\.0.*rerun rrd migrate"):
        read_recording(old)


def test_joint_order_is_fixed(tmp_path):
    with Recorder(tmp_path / "j.rrd", joints=["b", "a"]) as rec:
        rec.log_frame(0, 0.0, estimate={"a": 1.0, "b": 2.0})
        rec.log_frame(1, 0.1, estimate={"a": 3.0})
        with pytest.raises(ValueError, match="not in its joints"):
            rec.log_frame(2, 0.2, estimate={"c": 1.0})
    r = read_recording(tmp_path / "j.rrd")
    assert r["estimate/q"].names == ["b", "a"]
    assert r["estimate/q"].joint("a").tolist() == [1.0, 3.0]
    assert np.isnan(r["estimate/q"].joint("b")[1])


def test_spawn_without_a_display_records_to_the_file(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.warns(UserWarning, match="no display for a live Rerun viewer"):
        rec = Recorder(tmp_path / "s.rrd", spawn=True)
    with rec:
        rec.log_frame(0, 0.0, estimate={"a": 1.0})
    assert not rec.viewer and len(read_recording(tmp_path / "s.rrd")["estimate/q"]) == 1
