"""The camera interface: a source of :class:`rig.frame.Frame`."""

from __future__ import annotations

import inspect
from abc import ABC, abstractmethod

from rig.frame import Frame


class Camera(ABC):
    """A source of frames. ``read`` raises :class:`rig.errors.CameraError` on a lost device.

    Implementations: ``OpenCVCamera`` (device index or video file), ``rig.sim.SimCamera``,
    ``ReplayCamera`` (frames from a recording).
    """

    @abstractmethod
    def read(self) -> Frame:
        """The newest frame."""

    @abstractmethod
    def close(self) -> None:
        """Release the device."""

    def __enter__(self) -> "Camera":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def takes_timeout(camera) -> bool:
    """Whether ``camera.read`` takes a ``timeout`` (s), so that a reader can bound its wait."""
    try:
        return "timeout" in inspect.signature(camera.read).parameters
    except (TypeError, ValueError):
        return False


class OpenCVCamera(Camera):
    """A webcam (device index) or a video file through ``cv2.VideoCapture``.

    A device is read by a grabber thread that keeps only the newest frame, so a slow consumer gets
    the latest image rather than a queue of old ones (latency does not pile up; ``Frame.index``
    counts the frames skipped). ``Frame.t`` is ``time.monotonic()`` at capture, less ``time_origin``.

    A video file is read either as fast as ``read`` is called, every frame in order (``pace=False``,
    the default; ``Frame.t`` = frame number / the file's fps, s), or paced at the file's fps like a
    live camera (``pace=True``: a grabber thread, newest frame, monotonic times).

    Args:
        source: device index (``0``, or ``"0"``) or video file path.
        width, height: requested size, px (devices; the driver may choose another: see ``.width``,
            ``.height`` for what it delivers).
        fps: requested rate, Hz (devices).
        autofocus: False turns autofocus off where the driver supports it (the paper's C615: off).
        pace: for a file, deliver at its fps (True) or as fast as read (False).
        timeout: s without a new frame before ``read`` raises :class:`rig.errors.CameraError`.
        fourcc: pixel format asked of a device (``"MJPG"``: what webcams need for 720p at 30 fps;
            None leaves the driver's choice).
        time_origin: s subtracted from ``time.monotonic()`` for ``Frame.t`` (``rig.assembly`` passes
            its clock's ``origin``, so frame times and ``rig.clock.now()`` share one time base).
    """

    def __init__(self, source: int | str, *, width: int | None = None, height: int | None = None,
                 fps: float | None = None, autofocus: bool = False, pace: bool = False, timeout: float = 2.0,
                 fourcc: str | None = "MJPG", backend: int | None = None, time_origin: float = 0.0):
        import os
        import threading

        import cv2

        from rig.errors import CameraError

        self._cv2, self._error = cv2, CameraError
        if isinstance(source, str) and source.strip().isdigit():
            source = int(source)
        self.source = source
        self.is_file = not isinstance(source, int)
        self.timeout = float(timeout)
        self.time_origin = float(time_origin)
        self.pace = bool(pace) and self.is_file
        if self.is_file:
            if not os.path.isfile(str(source)):
                raise CameraError(f"video file {source} does not exist; give a device index (0, 1, ...) or the path "
                                  "of a video file")
            cap = cv2.VideoCapture(str(source)) if backend is None else cv2.VideoCapture(str(source), backend)
            if not cap.isOpened():
                raise CameraError(f"video file {source} cannot be opened by OpenCV (not a video, or a codec this "
                                  "OpenCV build lacks)")
        else:
            cap = cv2.VideoCapture(source) if backend is None else cv2.VideoCapture(source, backend)
            if not cap.isOpened():
                import glob

                devices = sorted(glob.glob("/dev/video*"))
                raise CameraError(f"camera device {source} cannot be opened: is it plugged in, and not held by another "
                                  f"program? Video devices here: {devices or 'none'}. Fix [camera] source in the rig file")
            if fourcc:
                # UVC webcams deliver 720p at 30 fps only compressed; raw YUYV drops to a few fps over USB 2.
                cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
            if width:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(width))
            if height:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(height))
            if fps:
                cap.set(cv2.CAP_PROP_FPS, float(fps))
            if not autofocus:
                cap.set(cv2.CAP_PROP_AUTOFOCUS, 0)  # ignored (returns False) where unsupported
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self._cap = cap
        self.fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or float(fps or 30.0)
        self.width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.frame_count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if self.is_file else None
        if not self.is_file and width and height and (self.width, self.height) != (int(width), int(height)):
            import logging

            logging.getLogger(__name__).warning("camera %s delivers %dx%d, not the %dx%d asked for", source,
                                                self.width, self.height, width, height)
        self._index = 0          # frames taken from the capture so far
        self._last = -1          # index of the frame handed out last
        self._closed = False
        self._ended = False
        self._failure: str | None = None
        self._slot: tuple | None = None
        self._cond = threading.Condition()
        self._thread = None
        if not self.is_file or self.pace:
            self._thread = threading.Thread(target=self._grab, name=f"camera {source}", daemon=True)
            self._thread.start()

    @classmethod
    def from_config(cls, camera_cfg, **kw) -> "OpenCVCamera":
        """The camera of a rig file's ``[camera]`` table (``rig.rigfile.CameraConfig``)."""
        from rig.errors import RigFileError

        if camera_cfg.source == "sim":
            raise RigFileError("[camera] source = \"sim\" is the simulated camera (rig.sim.SimCamera), not OpenCV")
        return cls(camera_cfg.source, width=camera_cfg.width, height=camera_cfg.height, fps=camera_cfg.fps, **kw)

    def _grab(self) -> None:
        import time

        period = 1.0 / self.fps if self.pace else 0.0
        t_next = time.monotonic()
        fails = 0
        while not self._closed:
            if period:
                delay = t_next - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                t_next = max(t_next + period, time.monotonic() - period)  # never try to catch up
            ok, img = self._cap.read()
            t = time.monotonic() - self.time_origin
            with self._cond:
                if self._closed:
                    return
                if not ok or img is None:
                    if self.is_file:
                        self._ended = True
                        self._cond.notify_all()
                        return
                    fails += 1
                    if fails >= 50:  # a device that fails every read has gone
                        self._failure = f"camera device {self.source} stopped delivering frames (read failed {fails} times)"
                        self._cond.notify_all()
                        return
                else:
                    fails = 0
                    self._slot = (img, t, self._index)
                    self._index += 1
                    self._cond.notify_all()
                    continue
            time.sleep(0.01)  # after a failed read; outside the lock, so read() and close() are not held up

    def read(self, timeout: float | None = None) -> Frame:
        """The newest frame not yet returned; CameraError at the end of a file or on a lost device.

        ``timeout``: s the caller waits at most (a loop's watchdog); past it
        :class:`rig.errors.FrameTimeout` (the device may come back). Without it, ``self.timeout``
        s without a frame means the device is lost."""
        import time

        from rig.errors import FrameTimeout

        if self._closed:
            raise self._error(f"camera {self.source} is closed")
        if self._thread is None:  # an unpaced file: every frame, in order
            ok, img = self._cap.read()
            if not ok or img is None:
                raise self._error(f"end of video file {self.source}: {self._index} frames were read")
            i = self._index
            self._index += 1
            self._last = i
            return Frame(img, i / self.fps, i)
        mine = timeout is not None and timeout < self.timeout
        deadline = time.monotonic() + (float(timeout) if mine else self.timeout)
        with self._cond:
            while self._slot is None or self._slot[2] <= self._last:
                if self._failure:
                    raise self._error(self._failure + ": check the cable and that no other program took it")
                if self._ended:
                    raise self._error(f"end of video file {self.source}: {self._index} frames were delivered")
                left = deadline - time.monotonic()
                if left <= 0 and mine:
                    raise FrameTimeout(f"camera {self.source}: no new frame within {timeout:.3f} s")
                if left <= 0:
                    raise self._error(f"camera {self.source} stopped delivering frames: none for {self.timeout:g} s "
                                      "(check the cable, the USB bandwidth, and that no other program took it)")
                self._cond.wait(left)
            img, t, i = self._slot
            self._last = i
        return Frame(img, t, i)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._cap.release()
