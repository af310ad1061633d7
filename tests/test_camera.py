"""OpenCVCamera on a real video file written with cv2.VideoWriter; missing device and file errors."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from rig.camera import OpenCVCamera
from rig.errors import CameraError, RigFileError
from rig.rigfile import CameraConfig

W, H, N, FPS = 96, 64, 15, 30.0


def _level(i: int) -> int:
    return 10 + 15 * i  # a grey level per frame, far enough apart to survive MJPG


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    p = tmp_path_factory.mktemp("video") / "clip.avi"
    w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    assert w.isOpened(), "this OpenCV build cannot write MJPG .avi"
    for i in range(N):
        w.write(np.full((H, W, 3), _level(i), np.uint8))
    w.release()
    return p


def test_file_every_frame_in_order_then_end_of_stream(video):
    with OpenCVCamera(str(video)) as cam:
        assert (cam.width, cam.height) == (W, H) and cam.fps == pytest.approx(FPS)
        frames = [cam.read() for _ in range(N)]
        with pytest.raises(CameraError, match="end of video file"):
            cam.read()
    assert [f.index for f in frames] == list(range(N))
    assert [f.t for f in frames] == pytest.approx([i / FPS for i in range(N)])
    levels = [float(f.image.mean()) for f in frames]
    assert levels == pytest.approx([_level(i) for i in range(N)], abs=3)
    assert frames[0].image.shape == (H, W, 3) and frames[0].image.dtype == np.uint8


def test_file_paced_at_its_fps(video):
    with OpenCVCamera(str(video), pace=True) as cam:
        t0 = time.monotonic()
        got = []
        with pytest.raises(CameraError, match="end of video file"):
            while True:
                got.append(cam.read())
        elapsed = time.monotonic() - t0
    # N frames at 30 fps take (N-1)/30 s at least; a consumer this fast loses none.
    assert elapsed >= (N - 2) / FPS
    assert len(got) >= N - 2
    assert all(b.index > a.index for a, b in zip(got, got[1:]))


def test_paced_file_gives_the_newest_frame_to_a_slow_reader(video):
    with OpenCVCamera(str(video), pace=True) as cam:
        first = cam.read()
        time.sleep(0.2)  # ~6 frame periods
        second = cam.read()
    assert second.index - first.index >= 4  # the frames in between were dropped, not queued


def test_missing_file_and_device(tmp_path):
    with pytest.raises(CameraError, match="does not exist"):
        OpenCVCamera(str(tmp_path / "none.avi"))
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"not a video at all" * 100)
    with pytest.raises(CameraError, match="cannot be opened"):
        OpenCVCamera(str(bad))
    with pytest.raises(CameraError, match="camera device 97 cannot be opened"):
        OpenCVCamera(97)


def test_from_config(video):
    with OpenCVCamera.from_config(CameraConfig(source=str(video), width=W, height=H, fps=FPS)) as cam:
        assert cam.read().index == 0
    with pytest.raises(RigFileError, match="simulated camera"):
        OpenCVCamera.from_config(CameraConfig(source="sim"))


def test_a_source_that_stops_delivering_is_a_camera_error(tmp_path):
    # A 2 fps file paced at its rate: the next frame is 0.5 s away, longer than the 0.2 s timeout.
    p = tmp_path / "slow.avi"
    w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 2.0, (W, H))
    for i in range(3):
        w.write(np.full((H, W, 3), _level(i), np.uint8))
    w.release()
    with OpenCVCamera(str(p), pace=True, timeout=0.2) as cam:
        cam.read()
        with pytest.raises(CameraError, match=r"stopped delivering frames: none for 0.2 s"):
            cam.read()
