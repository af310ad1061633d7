"""Telemetry: a run written to a Rerun ``.rrd`` file (Rerun 0.41), and read back.

Layout (DESIGN.md). Timelines ``frame`` (sequence: the loop's frame number) and ``time`` (duration,
s: the frame's image time). Entity paths:

=================  =========================================================================
``camera/image``   the camera frame, JPEG (``rr.EncodedImage``); every frame the caller passes one
``sensor/q``       the image sensor's reading, rad          ``sensor/sigma``   its σ, rad
``estimate/q``     the filter's joint estimate, rad         ``estimate/q_dot`` rad/s
``estimate/sigma`` the estimate's σ, rad                    ``target/q``       the target, rad
``command/q``      the goal sent to the servo, rad          ``servo/q``        the encoder, rad
``truth/q``        the simulator's true joint (simulation only), rad
``events``         ``rr.TextLog``: gating rejections, faults, limit hits, targets
=================  =========================================================================

**One entity per quantity, one scalar per joint**: each scalar path holds one ``rr.Scalars`` row
per frame, a vector in a fixed joint order, with a static ``rr.SeriesLines`` whose names are
``"<path>:<joint>"`` (``"estimate/q:b"``), so the viewer labels every line and the reader knows
the columns. A joint missing from one frame's dict is NaN there (a gap in the plot). The joint
order of a path is fixed by ``joints=`` or by the first dict logged to it.

:class:`Recorder` also writes a default blueprint (the image beside the estimate/target/command
plot, with sensor/servo/truth, σ and the event log) and ends cleanly so the file keeps its footer:
SIGTERM closes every open recording, then ``SystemExit(143)`` unwinds the program (``finally``
blocks run: servos turn their torque off); SIGINT raises KeyboardInterrupt as usual; a signal that
arrives while a frame is being written takes effect once that frame is complete; the context manager
or the exit hook closes the file. ``spawn=True`` opens a live viewer beside the file where one can run.

:func:`read_recording` reads a file back with ``rerun.chunk.RrdReader(path).stream()``: per entity
path the frame numbers, times and values; ``truncated`` for a file cut short (a killed run, read as
far as it goes); a file damaged in the middle is read around the damage (``rig.rrd_salvage``), with
the byte ranges that did not decode (``damaged``) and the frame and time ranges lost (``lost``); :class:`rig.errors.RecordingError` for a file that is not an ``.rrd`` or comes from
another Rerun minor version (``.rrd`` files migrate only one version ahead; use ``rerun rrd migrate``).
"""

from __future__ import annotations

import atexit
import logging
import math
import mmap
import os
import signal
import sys
import tempfile
import threading
import warnings
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Mapping

import numpy as np

from rig.errors import RecordingError

log = logging.getLogger(__name__)

SCALAR_PATHS = ("sensor/q", "sensor/sigma", "estimate/q", "estimate/q_dot", "estimate/sigma", "target/q",
                "command/q", "servo/q", "truth/q")
IMAGE_PATH = "camera/image"
EVENTS_PATH = "events"
ENTITY_PATHS = (IMAGE_PATH, *SCALAR_PATHS, EVENTS_PATH)
LEVELS = {"trace": "TRACE", "debug": "DEBUG", "info": "INFO", "warn": "WARN", "warning": "WARN", "error": "ERROR",
          "critical": "CRITICAL"}

# log_frame keyword → entity path
_KEYWORDS = {"sensor": "sensor/q", "sensor_sigma": "sensor/sigma", "estimate": "estimate/q",
             "estimate_q_dot": "estimate/q_dot", "estimate_sigma": "estimate/sigma", "target": "target/q",
             "command": "command/q", "servo": "servo/q", "truth": "truth/q"}


def _rerun():
    import rerun as rr

    return rr


def default_blueprint():
    """The viewer layout: the camera image beside the joint plots, events below."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin=IMAGE_PATH, name="camera"),
                         rrb.TextLogView(origin=EVENTS_PATH, name="events"), row_shares=[3, 1]),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/", contents=["estimate/q", "target/q", "command/q"],
                                   name="q: estimate, target, command (rad)"),
                rrb.TimeSeriesView(origin="/", contents=["sensor/q", "servo/q", "truth/q", "estimate/q"],
                                   name="q: sensor, servo, truth (rad)"),
                rrb.TimeSeriesView(origin="/", contents=["sensor/sigma", "estimate/sigma"], name="σ (rad)"),
            ),
            column_shares=[2, 3],
        ),
        collapse_panels=True,
    )


def viewer_can_run() -> bool:
    """Whether a live viewer window can open here (a display on Linux; macOS and Windows have one)."""
    if sys.platform.startswith("linux") or "bsd" in sys.platform:
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


_OPEN: "weakref.WeakSet[Recorder]" = weakref.WeakSet()
_HANDLERS_LOCK = threading.Lock()
_PREVIOUS: dict[int, object] = {}
_INSTALLED = False           # the exit hook
_SIGNALS_INSTALLED = False   # the SIGTERM/SIGINT handlers


def _close_all() -> None:
    for r in list(_OPEN):
        try:
            r.close()
        except Exception as e:  # closing at exit must never raise
            log.warning("closing recording %s at exit failed: %s", r.path, e)


def _act(signum: int, frame) -> None:
    prev = _PREVIOUS.get(signum)
    if signum == signal.SIGINT:
        # As Python does: KeyboardInterrupt; the context manager or the exit hook closes the file.
        if callable(prev):
            prev(signum, frame)  # Python's default_int_handler raises KeyboardInterrupt
            return
        raise KeyboardInterrupt
    _close_all()
    if callable(prev) and prev not in (signal.SIG_DFL, signal.SIG_IGN):
        # the program's own handler decides what the signal means (the command line's: one
        # exception, and a second signal during the shutdown it started is ignored)
        prev(signum, frame)
        return
    raise SystemExit(128 + signum)


def _on_signal(signum, frame) -> None:
    # A recorder this thread is writing a frame to finishes that frame first (no half frames in the
    # file); the signal takes effect right after. Otherwise it takes effect now.
    me = threading.get_ident()
    busy = [r for r in list(_OPEN) if r._owner == me]
    if busy:
        for r in busy:
            r._deferred = (signum, frame)
        return
    _act(signum, frame)


def _install_handlers() -> None:
    global _INSTALLED, _SIGNALS_INSTALLED
    with _HANDLERS_LOCK:
        if not _INSTALLED:
            atexit.register(_close_all)
            _INSTALLED = True
        # Signal handlers can be set from the main thread only: a first recorder made in another
        # thread leaves them to the next one made in the main thread.
        if _SIGNALS_INSTALLED or threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGTERM, signal.SIGINT):
            prev = signal.getsignal(sig)
            if prev is signal.SIG_IGN or (sig == signal.SIGINT and prev is signal.SIG_DFL):
                continue  # ignored on purpose (nohup, background jobs): leave it so
            _PREVIOUS[sig] = prev
            signal.signal(sig, _on_signal)
        _SIGNALS_INSTALLED = True


class Recorder:
    """Write one run to a Rerun ``.rrd`` file.

    Args:
        path: the ``.rrd`` file to write (parent folders are made).
        app_id: Rerun application id.
        joints: joint order for every scalar path (default: the first dict logged to each path).
        jpeg_quality: JPEG quality of ``camera/image`` (1..100).
        spawn: also open a live Rerun viewer (where one can run; a warning otherwise).
        blueprint: write the default blueprint into the file.
        recording_id: Rerun recording id (default: a fresh one).
    """

    def __init__(self, path: str | os.PathLike, *, app_id: str = "i2j", joints: list[str] | None = None,
                 jpeg_quality: int = 80, spawn: bool = False, blueprint: bool = True,
                 recording_id: str | None = None):
        rr = _rerun()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality = {jpeg_quality}; it is 1..100")
        self.jpeg_quality = int(jpeg_quality)
        self._joints = list(joints) if joints else None
        self._order: dict[str, list[str]] = {}
        # Re-entrant: the SIGTERM handler closes the recording in the main thread, possibly while that
        # thread is inside log_frame holding the lock; a plain Lock would deadlock there.
        self._lock = threading.RLock()
        self._owner: int | None = None      # thread inside log_frame/event now
        self._deferred: tuple | None = None  # a SIGTERM that arrived meanwhile
        self._closed = False
        self._frame = 0
        self._t = 0.0
        self.frames = 0
        self.rec = rr.RecordingStream(app_id, recording_id=recording_id)
        bp = default_blueprint() if blueprint else None
        self.viewer = False
        if spawn and not viewer_can_run():
            warnings.warn("no display for a live Rerun viewer (DISPLAY / WAYLAND_DISPLAY unset); recording to "
                          f"{self.path} only: open it later with `rerun {self.path}`", stacklevel=2)
        elif spawn:
            try:
                self.rec.spawn(connect=False)
                self.rec.set_sinks(rr.FileSink(str(self.path)), rr.GrpcSink(), default_blueprint=bp)
                self.viewer = True
            except Exception as e:  # no viewer binary, no display: the file is what matters
                warnings.warn(f"no live Rerun viewer ({e}); recording to {self.path} only", stacklevel=2)
        if not self.viewer:
            self.rec.save(str(self.path), default_blueprint=bp)
        _install_handlers()
        _OPEN.add(self)

    # -- logging
    def _set_time(self, frame: int, t: float) -> None:
        self.rec.set_time("frame", sequence=int(frame))
        self.rec.set_time("time", duration=float(t))

    def _scalars(self, path: str, values: Mapping[str, float | None]) -> None:
        rr = _rerun()
        order = self._order.get(path)
        if order is None:
            order = list(self._joints) if self._joints else list(values)
            extra = [k for k in values if k not in order]
            order += extra
            self._order[path] = order
            self.rec.log(path, rr.SeriesLines(names=[f"{path}:{j}" for j in order]), static=True)
        unknown = [k for k in values if k not in order]
        if unknown:
            raise ValueError(f"recording {self.path}: {path} got joint(s) {unknown} not in its joints {order}")
        vec = [float(values[j]) if values.get(j) is not None else math.nan for j in order]
        self.rec.log(path, rr.Scalars(vec))

    def log_frame(self, frame_index: int, t: float, image: np.ndarray | None = None, sensor=None, estimate=None,
                  target=None, command=None, servo=None, truth=None, *, sensor_sigma=None, estimate_q_dot=None,
                  estimate_sigma=None) -> None:
        """Log one frame of the loop.

        Args:
            frame_index: the ``frame`` timeline value.
            t: the ``time`` timeline value, s (the image's time).
            image: ``[H, W, 3]`` uint8 BGR, or None.
            sensor, estimate, target, command, servo, truth, sensor_sigma, estimate_q_dot,
                estimate_sigma: dicts joint name → value (rad, rad/s), or None to skip the path.
        """
        import cv2

        rr = _rerun()
        with self._lock:
            self._owner = threading.get_ident()
            try:
                if self._closed:
                    raise RecordingError(f"recording {self.path} is closed")
                self._frame, self._t = int(frame_index), float(t)
                self._set_time(self._frame, self._t)
                if image is not None:
                    img = np.ascontiguousarray(image)
                    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                        raise ValueError(f"camera image must be [H, W, 3] uint8 BGR, got {img.shape} {img.dtype}")
                    # OpenCV's JPEG encoder takes BGR as it is and is ~7x faster than rr.Image(...).compress().
                    ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
                    if not ok:
                        raise ValueError(f"recording {self.path}: frame {frame_index} does not encode as JPEG")
                    self.rec.log(IMAGE_PATH, rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
                given = {"sensor": sensor, "sensor_sigma": sensor_sigma, "estimate": estimate,
                         "estimate_q_dot": estimate_q_dot, "estimate_sigma": estimate_sigma, "target": target,
                         "command": command, "servo": servo, "truth": truth}
                for key, values in given.items():
                    if values is not None:
                        self._scalars(_KEYWORDS[key], values)
                self.frames += 1
            finally:
                self._owner = None
        if self._deferred is not None:
            self._deferred, pending = None, self._deferred
            _act(*pending)

    def event(self, text: str, level: str = "info", *, frame_index: int | None = None, t: float | None = None) -> None:
        """A line in ``events`` (level: debug, info, warn, error, critical), at the last frame unless given."""
        rr = _rerun()
        lv = LEVELS.get(str(level).lower(), str(level).upper())
        with self._lock:
            if self._closed:
                log.debug("event after close of %s: %s", self.path, text)
                return
            self._owner = threading.get_ident()
            try:
                self._set_time(self._frame if frame_index is None else frame_index, self._t if t is None else t)
                self.rec.log(EVENTS_PATH, rr.TextLog(str(text), level=lv))
            finally:
                self._owner = None
        if self._deferred is not None:
            self._deferred, pending = None, self._deferred
            _act(*pending)

    # -- lifetime
    def close(self) -> None:
        """Flush and close the file (writes its footer). Safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        try:
            self.rec.flush(timeout_sec=10.0)
        except RuntimeError as e:  # a live viewer that went away; the file sink still gets everything
            log.warning("recording %s: flushing to the live viewer failed: %s", self.path, e)
        finally:
            self.rec.disconnect()
            _OPEN.discard(self)

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Recorder({str(self.path)!r}, frames={self.frames})"


# ---------------------------------------------------------------------------------------------
# Reading back.


@dataclass
class Stream:
    """One entity path of a recording, sorted by frame.

    ``frames`` [N] int64, ``times`` [N] float64 s (NaN where a row had no time). ``values``:
    scalar paths [N, J] float64 (rad, rad/s; NaN: missing) with ``names`` the J joint names;
    ``camera/image`` a list of N encoded images (bytes; :meth:`image` decodes one to BGR);
    ``events`` a list of N strings with ``levels`` beside.
    """

    path: str
    frames: np.ndarray
    times: np.ndarray
    values: object
    names: list[str] = field(default_factory=list)
    levels: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.frames)

    def joint(self, name: str) -> np.ndarray:
        """One joint's column, [N]."""
        try:
            return self.values[:, self.names.index(name)]
        except ValueError:
            raise KeyError(f"{self.path} has no joint {name!r}; it has {self.names}") from None

    def as_dicts(self) -> list[dict[str, float]]:
        return [dict(zip(self.names, map(float, row))) for row in self.values]

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` of ``camera/image`` decoded, [H, W, 3] uint8 BGR."""
        import cv2

        img = cv2.imdecode(np.frombuffer(self.values[i], np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise RecordingError(f"{self.path} row {i}: the image does not decode")
        return img


@dataclass
class Recording:
    """A recording read back: ``streams`` by entity path (only the paths present)."""

    path: str
    truncated: bool
    streams: dict[str, Stream]
    rerun_version: str
    application_id: str = ""
    recording_id: str = ""
    #: byte ranges ``[start, end)`` of the file that did not decode (``read_recording``)
    damaged: list = field(default_factory=list)
    #: what the streams lost there: ``[{"frames": [a, b], "time": [t0, t1], "paths": [...]}]``
    lost: list = field(default_factory=list)

    def __getitem__(self, path: str) -> Stream:
        try:
            return self.streams[path]
        except KeyError:
            raise KeyError(f"recording {self.path} has no {path!r}; it has {sorted(self.streams)}") from None

    def __contains__(self, path: str) -> bool:
        return path in self.streams

    @property
    def paths(self) -> list[str]:
        return sorted(self.streams)

    @property
    def joints(self) -> list[str]:
        out: list[str] = []
        for s in self.streams.values():
            out += [n for n in s.names if n not in out]
        return out

    @property
    def frames(self) -> int:
        """Frames of the longest stream."""
        return max((len(s) for s in self.streams.values() if s.path != EVENTS_PATH), default=0)


def _installed_version() -> tuple[int, int, int]:
    rr = _rerun()
    parts = rr.__version__.split(".")
    return int(parts[0]), int(parts[1]), int("".join(c for c in parts[2] if c.isdigit()) or 0)


def _scan(path: Path) -> tuple[tuple[int, int, int], bool]:
    """Header version and whether the file ends with a footer."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(12)
        if len(head) < 4 or head[:4] != b"RRF2":
            what = "is empty" if size == 0 else f"starts with {head[:4]!r}, not the Rerun header 'RRF2'"
            raise RecordingError(f"{path} is not a Rerun recording (.rrd): it {what}")
        if len(head) < 12:
            raise RecordingError(f"{path} is a Rerun recording cut short inside its header ({size} bytes): nothing to read")
        version = (head[4], head[5], head[6])
        f.seek(max(0, size - 16))
        footer = b"RRF2FOOT" in f.read(16)
    return version, footer


def read_recording(path: str | os.PathLike) -> Recording:
    """Read a recording written by :class:`Recorder` (or any Rerun 0.41 ``.rrd`` with these paths).

    A file cut short (no footer: a run killed by SIGKILL or a power cut) is read as far as its last
    complete message, with ``truncated=True``. A file damaged in the middle (flipped bytes, a lost
    block) is read around the damage (``rig.rrd_salvage``): every message that decodes is read,
    ``damaged`` gives the byte ranges that did not and ``lost`` the frame and time ranges missing
    from the streams. Raises :class:`RecordingError` for a missing file, a file that is not an
    ``.rrd``, or one from another Rerun minor version.
    """
    from rig.rrd_salvage import walk

    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"recording {p} does not exist" + (" (it is a folder)" if p.is_dir() else ""))
    version, footer = _scan(p)
    mine = _installed_version()
    vtext = ".".join(map(str, version))
    if version[:2] != mine[:2]:
        raise RecordingError(
            f"{p} was written by Rerun {vtext}; this installation reads Rerun {mine[0]}.{mine[1]} files. Read it with "
            f"rerun-sdk=={version[0]}.{version[1]}.*, or convert it (rerun rrd migrate, from a Rerun at most one minor "
            "version newer than the file)")
    truncated = not footer
    with open(p, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
        msgs, skipped = walk(data)
        if truncated and skipped and skipped[-1][1] == len(data):
            skipped = skipped[:-1]  # the message the run was killed in: cut short, not damaged
        whole_failed = False
        if not skipped:
            try:
                # a file cut short: a copy of its complete messages is read
                return _read_clean(data[:msgs[-1].end] if truncated and msgs else None, p, truncated, vtext)
            except _Damaged as e:
                log.warning("%s: a damaged message (%s); reading around it", p, e)
                whole_failed = True
        # walked once: the salvage reads the same messages (and, where the whole failed, not it again)
        return _read_around_damage(data, msgs, skipped, p, truncated, vtext, whole_failed)


class _Damaged(Exception):
    """A message of the file did not decode."""


def _decode(path: str, shown: Path) -> tuple[object, dict, dict, int]:
    """Decode the ``.rrd`` at ``path``: ``(store, rows, names, malformed)`` of its first recording
    (see :func:`_collect`; ``malformed``: chunks that decoded without their rows); :class:`_Damaged`
    where a message does not decode."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer/manifest": we report truncated ourselves
        try:
            reader = RrdReader(path)
            stores = reader.recordings()
        except (RuntimeError, ValueError, OSError) as e:
            raise RecordingError(f"{shown} cannot be read as a Rerun recording: {e}") from None
        if not stores:
            raise RecordingError(f"{shown} holds no recording (only {len(reader.blueprints())} blueprint(s))")
        rows: dict[str, dict[str, list]] = {}
        names: dict[str, list[str]] = {}
        malformed = 0
        try:
            for chunk in reader.stream(store=stores[0]):
                malformed += not _collect(chunk, rows, names)
        except RuntimeError as e:
            raise _Damaged(str(e)) from None
    return stores[0], rows, names, malformed


def _read_clean(data: bytes | None, shown: Path, truncated: bool, vtext: str) -> Recording:
    """The recording at ``shown`` whose framing is whole, or of ``data`` (its complete messages,
    where it was cut short)."""
    if data is None:
        store, rows, names, malformed = _decode(str(shown), shown)
    else:
        fd, tmp = tempfile.mkstemp(suffix=".rrd", prefix="i2j-trunc-")
        try:
            with os.fdopen(fd, "wb") as out:
                out.write(data)
            store, rows, names, malformed = _decode(tmp, shown)
        finally:
            os.unlink(tmp)
    streams = {path: _stream(path, r, names.get(path, [])) for path, r in rows.items()}
    gaps = []
    if malformed:  # a message decoded but lost its rows (a flipped byte in a column's name)
        gaps = lost_ranges(streams)
        log.warning("%s: %d damaged chunk(s); lost %s", shown, malformed, _gap_text(gaps))
    return Recording(str(shown), truncated, streams, vtext, store.application_id, store.recording_id, lost=gaps)


def _gap_text(gaps: list[dict]) -> str:
    return ", ".join(f"frames {g['frames'][0]}-{g['frames'][1]} ({g['time'][0]:.3f}-{g['time'][1]:.3f} s) of "
                     f"{', '.join(g['paths'])}" for g in gaps) or "no frame"


def _merge(ranges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Byte ranges ``[start, end)`` sorted, touching ones joined."""
    out: list[tuple[int, int]] = []
    for a, b in sorted(ranges):
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def _read_around_damage(data: bytes, msgs: list, skipped: list[tuple[int, int]], shown: Path, truncated: bool,
                        vtext: str, whole_failed: bool = False) -> Recording:
    """Every message of ``data`` (walked into ``msgs``, with the byte ranges ``skipped`` where the
    framing broke; ``rig.rrd_salvage.walk``) that decodes (``rig.rrd_salvage.salvage``), the
    damaged byte ranges and the frame and time ranges the streams lost."""
    from rig.rrd_salvage import salvage

    def decode(path: str):
        try:
            return _decode(path, shown)
        except RecordingError as e:
            raise _Damaged(str(e)) from None

    def opens(path: str) -> bool:
        from rerun.chunk import RrdReader

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                reader = RrdReader(path)
                return bool(reader.recordings() or reader.blueprints())
        except (RuntimeError, ValueError, OSError):
            return False

    parts, lost = salvage(data, msgs, decode, opens, whole_failed=whole_failed)
    if not parts:
        raise RecordingError(f"{shown} is damaged beyond use: no message of it decodes")
    rows: dict[str, dict[str, list]] = {}
    names: dict[str, list[str]] = {}
    for _store, r, n, _malformed in parts:
        for path, cols in r.items():
            mine = rows.setdefault(path, {"frames": [], "times": [], "values": [], "levels": []})
            for k, v in cols.items():
                mine[k] += v
        names.update(n)
    streams = {path: _stream(path, r, names.get(path, _names_like(r, names))) for path, r in rows.items()}
    damaged = _merge(lost + skipped)
    gaps = lost_ranges(streams)
    log.warning("%s: damaged at bytes %s; lost %s", shown, ", ".join(f"{a}-{b}" for a, b in damaged), _gap_text(gaps))
    store = parts[0][0]
    return Recording(str(shown), truncated, streams, vtext, store.application_id, store.recording_id,
                     damaged=damaged, lost=gaps)


def _names_like(r: dict, names: dict) -> list[str]:
    """Joint names for a path whose static names were lost: another path's of the same width."""
    width = max((len(v) for v in r["values"] if isinstance(v, list)), default=0)
    return next((n for n in names.values() if len(n) == width), [])


def lost_ranges(streams: Mapping[str, Stream]) -> list[dict]:
    """The frame ranges missing from the streams of a damaged recording, merged over the paths:
    ``[{"frames": [first, last], "time": [t_first, t_last] (s), "paths": [...]}]``.

    Every stream but ``events`` is logged at a fixed frame stride (1, or the image stride): a frame
    of that stride missing between the recording's first and last frame was lost. Times come from
    the frames other streams kept (interpolated between them where every stream lost a frame)."""
    regular = [s for s in streams.values() if s.path != EVENTS_PATH and len(s) >= 2]
    if not regular:
        return []
    allf = np.concatenate([s.frames for s in regular])
    allt = np.concatenate([s.times for s in regular])
    ok = np.isfinite(allt)
    kf, idx = np.unique(allf[ok], return_index=True)
    kt = allt[ok][idx]
    lo, hi = int(allf.min()), int(allf.max())
    spans: list[list] = []
    for s in regular:
        stride = max(1, int(np.median(np.diff(s.frames))))
        expect = np.arange(lo + (int(s.frames[0]) - lo) % stride, hi + 1, stride)
        miss = np.setdiff1d(expect, s.frames)
        for run in np.split(miss, np.flatnonzero(np.diff(miss) > stride) + 1) if len(miss) else []:
            spans.append([int(run[0]), int(run[-1]), {s.path}])
    spans.sort(key=lambda x: x[0])
    merged: list[list] = []
    for a, b, ps in spans:
        if merged and a <= merged[-1][1] + 1:
            merged[-1][1] = max(merged[-1][1], b)
            merged[-1][2] |= ps
        else:
            merged.append([a, b, set(ps)])
    return [{"frames": [a, b], "time": [float(np.interp(a, kf, kt)), float(np.interp(b, kf, kt))],
             "paths": sorted(ps)} for a, b, ps in merged]


#: the column each entity path's rows carry (Recorder writes nothing else to them)
_COLUMN = {IMAGE_PATH: "EncodedImage:blob", EVENTS_PATH: "TextLog:text"}


def _collect(chunk, rows: dict, names: dict) -> bool:
    """File ``chunk``'s rows under its entity path in ``rows`` (static series names in ``names``).
    False for a chunk of one of our paths without its frame or value column: it decoded, but a
    damaged byte took its rows with it."""
    import pyarrow as pa

    path = chunk.entity_path.lstrip("/")
    if path not in ENTITY_PATHS:
        return True
    rb = chunk.to_record_batch()
    cols = set(rb.schema.names)
    if chunk.is_static:
        if "SeriesLines:names" in cols:
            for row in rb.column("SeriesLines:names").to_pylist():
                if row:
                    names[path] = [n[len(path) + 1:] if n.startswith(path + ":") else n for n in row]
        return True
    if "frame" not in cols or _COLUMN.get(path, "Scalars:scalars") not in cols:
        return False
    n = rb.num_rows
    frames = rb.column("frame").cast(pa.int64()).to_numpy(zero_copy_only=False)
    if "time" in cols:
        t = rb.column("time").cast(pa.int64())
        times = np.array([np.nan if v is None else v * 1e-9 for v in t.to_pylist()], float)
    else:
        times = np.full(n, np.nan)
    r = rows.setdefault(path, {"frames": [], "times": [], "values": [], "levels": []})
    if path == IMAGE_PATH:
        blobs = rb.column("EncodedImage:blob")
        for i in range(n):  # per row through Arrow: ~10x faster than to_pylist() on the bytes
            sc = blobs[i]
            if sc.is_valid and len(sc.values):
                r["frames"].append(frames[i]); r["times"].append(times[i])
                r["values"].append(sc.values[0].values.to_numpy(zero_copy_only=False).tobytes())
    elif path == EVENTS_PATH:
        texts = rb.column("TextLog:text").to_pylist()
        levels = rb.column("TextLog:level").to_pylist() if "TextLog:level" in cols else [None] * n
        for i, v in enumerate(texts):
            if v:
                r["frames"].append(frames[i]); r["times"].append(times[i]); r["values"].append(v[0])
                r["levels"].append((levels[i] or ["INFO"])[0])
    else:
        for i, v in enumerate(rb.column("Scalars:scalars").to_pylist()):
            if v is not None:
                r["frames"].append(frames[i]); r["times"].append(times[i])
                r["values"].append([np.nan if x is None else x for x in v])
    return True


def _stream(path: str, r: dict, names: list[str]) -> Stream:
    frames = np.asarray(r["frames"], np.int64)
    times = np.asarray(r["times"], float)
    order = np.argsort(frames, kind="stable")
    frames, times = frames[order], times[order]
    if path in (IMAGE_PATH, EVENTS_PATH):
        values = [r["values"][i] for i in order]
        levels = [r["levels"][i] for i in order] if path == EVENTS_PATH else []
        return Stream(path, frames, times, values, [], levels)
    width = max((len(v) for v in r["values"]), default=len(names))
    arr = np.full((len(frames), width), np.nan)
    for k, i in enumerate(order):
        v = r["values"][i]
        arr[k, :len(v)] = v
    names = names if len(names) == width else [f"j{k}" for k in range(width)]
    return Stream(path, frames, times, arr, list(names))


def iter_images(recording: Recording) -> Iterator[tuple[int, float, np.ndarray]]:
    """``(frame, t, BGR image)`` for every recorded camera frame."""
    if IMAGE_PATH not in recording:
        return
    s = recording[IMAGE_PATH]
    for i in range(len(s)):
        yield int(s.frames[i]), float(s.times[i]), s.image(i)
