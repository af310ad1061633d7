"""Offline replay of a logged run: re-estimate, smooth, and re-run the loop on the recorded images.

``i2j replay RUN.rrd [--model MODEL] [--calib CALIB.toml] [--report DIR] [--json]``

A recording (``rig.telemetry``, one Rerun ``.rrd`` per run) holds the camera images, the sensor's
readings, the filter's estimates, the targets, the commands and, on the simulated rig, the truth.
Replay reads it back (``rig.telemetry.read_recording``) and does three things:

1. **Sensor.** With ``--model`` the sensor is re-run on every recorded image (the same model or
   another), batched; without it the recorded readings are used as they are.
2. **Filter and smoother.** The readings go through a fresh ``estimation.JointFilter`` (the live
   loop's, from ``controller.loop_parts``: its plants, nominal or of ``--calib``, and its settings)
   driven by the *recorded* commands (those moved
   the arm the images show), then through the RTS smoother (``estimation.smoother.smooth``).
3. **Loop.** The image stream is replayed through the same :class:`controller.servo_loop.ServoLoop`
   code as the live run, its servos replaced by :class:`RecordingServo` (which logs every command
   and drives nothing), its camera by ``rig.replay_camera.ReplayCamera`` on a simulated clock that
   follows the recorded image times. Its commands are compared with the recorded ones: with the
   recorded readings and the same settings they agree, so a change of model or settings shows as
   a change of command.

Summary: ``{"frames", "truncated", "joints": {joint: {"rmse_old", "rmse_new", "rmse_smoothed",
...}}, "speedup", ...}``: ``rmse_*`` against the recorded truth where there is one (simulated
runs), else null (and the RMS difference new − old instead). A recording cut short (a killed run)
is read as far as it goes and says so (``truncated: true``); one damaged in the middle is read
around the damage, and ``lost`` gives the time ranges (s) it lost (``lost_frames`` the frame
ranges, ``damaged_bytes`` the byte ranges that did not decode); one from another Rerun version is
refused by ``read_recording`` with what to do.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rig.servo import Servo

__all__ = ["RecordingServo", "RecordedSensor", "BatchedReplayCamera", "MemoryRecorder", "ReplayRig", "replay", "ReplayResult"]


class RecordingServo(Servo):
    """A servo that drives nothing and remembers every command: ``commands`` is a list of
    ``(t, q)`` (s on ``clock``, rad). ``read()`` returns None (no encoder), as a sensorless rig."""

    def __init__(self, name: str, clock) -> None:
        self.name, self.clock = name, clock
        self.commands: list[tuple[float, float]] = []
        self.torque_on = True
        self.closed = False

    def command(self, q: float) -> None:
        self.commands.append((float(self.clock.now()), float(q)))

    def read(self) -> float | None:
        return None

    def torque(self, on: bool) -> None:
        self.torque_on = bool(on)

    def close(self) -> None:
        self.closed = True


@dataclass(frozen=True)
class _Reading:
    """A sensor reading as ``JointFilter.update`` takes it (rad, s)."""

    t: float
    q: dict
    sigma: dict
    frame_index: int
    latency: float = 0.0


class RecordedSensor:
    """Readings looked up by frame number: ``measure(frame)`` returns the reading logged (or
    computed beforehand) for ``frame.index``. Used to replay the recorded sensor, or a re-run
    one whose readings were computed in batches."""

    def __init__(self, joints: list[str], readings: dict[int, _Reading], blind_sigma: float | None = None) -> None:
        self.joints = list(joints)
        self.readings = readings
        # the re-run sensor's blind σ (controller.blind); None: the default (recorded readings)
        self.blind_sigma = blind_sigma

    def measure(self, frame) -> _Reading:
        r = self.readings.get(int(frame.index))
        if r is None:
            nan = {n: math.nan for n in self.joints}
            return _Reading(float(frame.t), dict(nan), {n: math.inf for n in self.joints}, int(frame.index))
        return r


class MemoryRecorder:
    """A ``rig.telemetry.Recorder``-shaped sink that keeps every logged frame in memory."""

    def __init__(self) -> None:
        self.frames: list[dict] = []
        self.events: list[tuple[str, str]] = []

    def log_frame(self, frame_index: int, t: float, image=None, **kw) -> None:
        self.frames.append({"frame": int(frame_index), "t": float(t), **{k: v for k, v in kw.items() if v is not None}})

    def event(self, text: str, level: str = "info", **_kw) -> None:
        self.events.append((level, text))

    def close(self) -> None:
        pass


def _col(stream, joints: list[str]) -> dict[str, np.ndarray]:
    return {n: (stream.joint(n) if n in stream.names else np.full(len(stream), np.nan)) for n in joints}


def _at_frames(stream, joints: list[str], frames: np.ndarray) -> dict[str, np.ndarray]:
    """A stream's values at the given frame numbers (NaN where it has none)."""
    idx = {int(f): i for i, f in enumerate(stream.frames)}
    cols = _col(stream, joints)
    rows = np.array([idx.get(int(f), -1) for f in frames])
    return {n: np.where(rows >= 0, c[np.clip(rows, 0, None)] if len(c) else np.nan, np.nan) for n, c in cols.items()}


def _rmse(a: np.ndarray, b: np.ndarray) -> float | None:
    ok = np.isfinite(a) & np.isfinite(b)
    return float(np.sqrt(np.mean((a[ok] - b[ok]) ** 2))) if ok.any() else None


@dataclass
class ReplayResult:
    """What a replay found (rad, s); ``summary()`` is the JSON of ``i2j replay``."""

    path: str
    truncated: bool
    joints: list[str]
    frames: np.ndarray              # [N] recorded frame numbers with an image
    t: np.ndarray                   # [N] image times, s
    old: dict                       # recorded streams at those frames: sensor, sigma, estimate, command, truth
    new: dict                       # sensor, sigma, estimate (filter), smoothed, smoothed_sigma
    loop_commands: dict             # {joint: (t [M], q [M])} from the RecordingServo
    model: str | None
    timing: dict = field(default_factory=dict)
    events: list = field(default_factory=list)
    lost: list = field(default_factory=list)     # frame and time ranges the recording lost (rig.telemetry)
    damaged: list = field(default_factory=list)  # byte ranges of the file that did not decode

    def summary(self) -> dict:
        truth = self.old.get("truth")
        joints = {}
        for n in self.joints:
            d: dict = {}
            tr = truth[n] if truth is not None else None
            if tr is not None and np.isfinite(tr).any():
                d["rmse_old"] = _rmse(self.old["estimate"][n], tr)
                d["rmse_new"] = _rmse(self.new["estimate"][n], tr)
                d["rmse_smoothed"] = _rmse(self.new["smoothed"][n], tr)
                d["rmse_sensor_old"] = _rmse(self.old["sensor"][n], tr)
                d["rmse_sensor_new"] = _rmse(self.new["sensor"][n], tr)
                d["against"] = "truth"
            else:
                d.update(rmse_old=None, rmse_new=None, rmse_smoothed=None, against="none (no truth recorded)")
                d["rms_new_minus_old"] = _rmse(self.new["estimate"][n], self.old["estimate"][n])
            tc, qc = self.loop_commands.get(n, (np.zeros(0), np.zeros(0)))
            rec_cmd = self.old["command"][n]
            if len(tc) and np.isfinite(rec_cmd).any():
                # the loop's command at each recorded frame time vs the recorded command
                k = np.searchsorted(tc, self.t + 1e-3, side="right") - 1
                mine = np.where(k >= 0, qc[np.clip(k, 0, None)], np.nan)
                d["command_rms_diff"] = _rmse(mine, rec_cmd)
            joints[n] = d
        out = {"frames": int(len(self.frames)), "truncated": bool(self.truncated), "joints": joints,
               "model": self.model or "recorded readings", "recording": self.path,
               "lost": [list(g["time"]) for g in self.lost], "lost_frames": [list(g["frames"]) for g in self.lost],
               "damaged_bytes": [list(d) for d in self.damaged]}
        out.update(self.timing)
        if self.truncated:
            out["note"] = (f"the recording was cut short (no footer: the run was killed); read as far as it goes, "
                           f"{len(self.frames)} frames up to t = {float(self.t[-1]) if len(self.t) else 0.0:.3f} s")
        if self.lost:
            out["lost_note"] = "the recording is damaged; lost: " + ", ".join(
                f"{g['time'][0]:.3f}-{g['time'][1]:.3f} s (frames {g['frames'][0]}-{g['frames'][1]} of "
                f"{', '.join(g['paths'])})" for g in self.lost)
        return out


class ReplayRig:
    """What ``controller.servo_loop.build_loop`` needs of an open rig, for a replay: the rig
    file's configuration, :class:`RecordingServo` s, a simulated clock that follows the recorded
    image times, the replayed camera, and no truth (the recorded truth is compared afterwards)."""

    def __init__(self, cfg, joints: list[str], camera, clock) -> None:
        from rig.rigfile import RigConfig

        self.cfg = RigConfig(camera=cfg.camera, joints=[cfg.joint(n) for n in joints], gripper=None, path=cfg.path)
        self.clock = clock
        self.camera = camera
        self.servos = {n: RecordingServo(n, clock) for n in joints}

    def truth(self) -> None:
        return None

    def close(self) -> None:
        for s in self.servos.values():
            s.close()


class BatchedReplayCamera:
    """The recorded image stream as camera frames, on a simulated clock that follows the recorded
    image times, with the sensor run ahead in batches.

    Every ``read()`` returns the next recorded frame (``rig.Frame``: decoded BGR image, recorded
    ``time`` and ``frame`` number), first letting ``clock`` run to its time. With a ``sensor``
    (an ``i2j.JointSensor``) it decodes ``batch`` frames at a time, prepares them for the network
    (``sensor.preprocess.batch_uint8``) and runs ``sensor.predict_prepared`` on them together,
    and files each reading under its frame number in ``readings``, which a
    :class:`RecordedSensor` then serves to the loop. With ``prefetch``, ``workers`` threads each
    take a whole batch ahead — decode, preparation and the network (OpenCV and the engines release
    the GIL) — while this thread runs the loop on the current one: up to ``workers`` batches in
    flight, so on 2 cores the network runs on both while the loop runs too. Every batch holds the
    same frames as without prefetch and goes through the same call, so the readings are bit for
    bit those of the sequential path. Threads gain only where cores are free; on cores busy with
    other work the worker measured slower than without (docs/journal/replay.md), so
    ``prefetch=None`` (default) turns it on only where the 1-minute load average leaves a core
    free (:func:`i2j.sensor.engine.free_core`), and ``workers=None`` (default) is the usable cores. A frame that
    does not decode raises ``rig.errors.RecordingError`` naming its row, frame number and time, at
    the same ``read()`` with or without prefetch.
    Without a sensor the readings are the recorded ones (``readings`` given) and the images are
    not decoded (``Frame.image`` is an empty array): nothing looks at them.
    Raises ``rig.errors.CameraError`` at the end of the recording, as ``ReplayCamera`` does.
    ``close()`` stops the workers.

    Timing (s): ``sensor_s`` the time ``read()`` spent on the sensor (waiting for a batch's
    readings, or making them); ``prepare_s`` the time spent decoding and preparing, in whichever
    thread did it, ``prepare_cpu_s`` the CPU time that took.
    """

    def __init__(self, stream, clock, joints: list[str], readings: dict, sensor=None, batch: int = 16,
                 latency: float | None = None, truncated: bool = False, prefetch: bool | None = None,
                 workers: int | None = None) -> None:
        self.stream, self.clock, self.joints, self.readings = stream, clock, list(joints), readings
        from i2j.sensor.engine import free_core, usable_cores

        self.sensor, self.batch = sensor, max(1, int(batch))
        self.prefetch = sensor is not None and (free_core() if prefetch is None else bool(prefetch))
        self.workers = max(1, int(workers if workers is not None else usable_cores()))
        self.latency = latency  # s, the live camera's (for the loop's design); None: unknown
        self.fps = 30.0
        self.truncated = truncated
        self.count = 0
        self._buf: list = []
        self.sensor_s = 0.0
        self.prepare_s = 0.0
        self.prepare_cpu_s = 0.0
        self._empty = np.zeros((0, 0, 3), np.uint8)
        self._pool = None            # concurrent.futures executor, made on first use
        self._ahead: list = []       # [(lo, hi, Future)] of the batches in flight, in row order
        self._closed = False

    def _sense(self, lo: int, hi: int) -> tuple[list, np.ndarray, np.ndarray, float, float]:
        """Rows ``lo..hi-1``: the decoded BGR frames, the sensor's ``(values, sigma)`` of them, and
        the seconds decoding and preparing took with this thread's CPU seconds."""
        from rig.errors import RecordingError

        t0, c0 = time.perf_counter(), time.thread_time()
        s, ims = self.stream, []
        for i in range(lo, hi):
            try:
                ims.append(s.image(i))
            except RecordingError as e:
                raise RecordingError(f"{e} (frame {int(s.frames[i])}, t = {float(s.times[i]):.3f} s): the recording is "
                                     "damaged there; replay without --model uses its recorded readings") from e
        x = self.sensor.preprocess.batch_uint8(ims)
        dt, dc = time.perf_counter() - t0, time.thread_time() - c0
        v, sg = self.sensor.predict_prepared(x)
        return ims, v, sg, dt, dc

    def _take(self, lo: int, hi: int) -> tuple[list, np.ndarray, np.ndarray]:
        """Rows ``lo..hi-1`` sensed: a worker's result where it was asked ahead (its error, a frame
        that does not decode, is raised here, as the sequential path raises it), else made here;
        then the workers are asked for the batches after, up to ``workers`` in flight."""
        if not (self._ahead and self._ahead[0][:2] == (lo, hi)):
            self._cancel()
        if self.prefetch and not self._closed:
            self._ask(lo)  # this batch too, where nothing was asked yet: the workers start together
        if self._ahead and self._ahead[0][:2] == (lo, hi):
            ims, v, sg, dt, dc = self._ahead.pop(0)[2].result()
        else:
            ims, v, sg, dt, dc = self._sense(lo, hi)
        self.prepare_s += dt
        self.prepare_cpu_s += dc
        if self.prefetch and not self._closed:
            self._ask(hi)
        return ims, v, sg

    def _ask(self, lo: int) -> None:
        """Ask the workers for the batches from row ``lo`` (or after those in flight), up to
        ``workers`` of them in flight."""
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="replay-decode")
        n = len(self.stream)
        nxt = self._ahead[-1][1] if self._ahead else lo
        while len(self._ahead) < self.workers and nxt < n:
            nhi = min(n, nxt + self.batch)  # the sequential path's batches, so its readings
            self._ahead.append((nxt, nhi, self._pool.submit(self._sense, nxt, nhi)))
            nxt = nhi

    def _cancel(self) -> None:
        ahead, self._ahead = self._ahead, []
        for f in ahead:
            f[2].cancel()

    def _fill(self) -> None:
        from rig.frame import Frame

        s, n = self.stream, len(self.stream)
        lo, hi = self.count, min(n, self.count + self.batch)
        if self.sensor is None:
            self._buf = [Frame(self._empty, float(s.times[i]), int(s.frames[i])) for i in range(lo, hi)]
            return
        t0 = time.perf_counter()
        ims, v, sg = self._take(lo, hi)
        col = [self.sensor.joints.index(j) for j in self.joints]
        for k, i in enumerate(range(lo, hi)):
            f = int(s.frames[i])
            self.readings[f] = _Reading(float(s.times[i]), {j: float(v[k, c]) for j, c in zip(self.joints, col)},
                                        {j: float(sg[k, c]) for j, c in zip(self.joints, col)}, f)
        self.sensor_s += time.perf_counter() - t0
        self._buf = [Frame(im, float(s.times[i]), int(s.frames[i])) for im, i in zip(ims, range(lo, hi))]

    def read(self):
        from rig.errors import CameraError

        if not self._buf:
            if self.count >= len(self.stream):
                raise CameraError(f"end of the recording: all {len(self.stream)} camera frames were read"
                                  + (" (the file was cut short)" if self.truncated else ""))
            self._fill()
        frame = self._buf.pop(0)
        self.count += 1
        if frame.t > self.clock.now():
            self.clock.sleep_until(frame.t)
        return frame

    def close(self) -> None:
        """Drop the buffered frames and stop the workers (waits for the batches they are on, ~0.1 s)."""
        self._closed = True
        self._buf = []
        self._cancel()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def replay(path, *, model: str | None = None, rig: str = "sim", calib: str | dict | None = None,
           batch: int = 16, camera_latency: float | None = None, progress=None, prefetch: bool | None = None,
           workers: int | None = None, threads: int | None = 1) -> ReplayResult:
    """Replay the recording at ``path`` (see the module docstring).

    Args:
        model: a checkpoint path or shipped name to re-run the sensor with, or a loaded
            ``i2j.JointSensor``; None: the recorded readings.
        rig: the rig file (or ``"sim"``) the run was made on: joint limits and nominal plants of the loop.
        calib: a ``CALIB.toml`` path or loaded dict: the filter's and the loop's process model.
        batch: images per sensor batch (16: on ONNX Runtime as cheap per frame as 32, 2.43 against
            2.42 ms of CPU, and twice as many batches to share among the workers; a recording of
            20 frames is then two batches, not one).
        camera_latency: s, the live camera's latency the loop was designed for (default: 0 for
            the simulated rig's camera, else unknown: one frame period, as ``build_loop`` assumes).
        prefetch: with ``model``, worker threads decode, prepare and run the network on the
            next batches while the loop runs on this one (same readings, bit for bit; False: one
            after the other in this thread; None, the default: where a core is free,
            :func:`i2j.sensor.engine.free_core`).
        workers: threads for ``prefetch``, each on a whole batch (None: the usable cores).
        threads: with ``model``, the network's intra-op threads during the replay (default 1, as
            the live loop runs it: the cores go to the workers, each a batch; restored
            afterwards); None: the sensor's setting as it is. The thread count may change the
            network's float32 rounding (~1e-7 rad; on ONNX Runtime here it did not), prefetch
            does not.
    """
    from controller.calibration import load_calibration
    from controller.rig_sensor import ignored_note
    from rig.load import load_rig

    _import_rerun()
    say = progress or (lambda s: None)
    t_wall0, cpu0 = time.perf_counter(), time.process_time()
    rec, img, frames, t, joints = _read(path)
    t_read = time.perf_counter() - t_wall0
    cfg = load_rig(rig)
    if camera_latency is None and cfg.camera.source == "sim":
        camera_latency = 0.0
    if isinstance(calib, (str, Path)):
        calib = load_calibration(calib)
    old = {k: (_at_frames(rec[p], joints, frames) if p in rec else None)
           for k, p in (("sensor", "sensor/q"), ("sigma", "sensor/sigma"), ("estimate", "estimate/q"),
                        ("command", "command/q"), ("target", "target/q"), ("truth", "truth/q"))}
    # the sensor: re-run (batched, inside the replay camera) or the recorded readings
    sensor, model_name, joints, readings, t_load = _sensor(path, rec, model, old, frames, t, joints)
    # the model's readings of joints the recording's rig did not wire are ignored, said once
    notes = [n for n in ((ignored_note(sensor, joints),) if sensor is not None else ()) if n]
    for k in ("sensor", "estimate", "command", "target"):
        if old[k] is None:
            old[k] = {n: np.full(len(frames), np.nan) for n in joints}
    # 1. the image stream through the same ServoLoop (build_loop), servos replaced by recorders
    recorded = RecordedSensor(joints, readings, blind_sigma=getattr(sensor, "blind_sigma", None))
    lr = _replay_loop(rec, img, frames, t, joints, cfg, calib, recorded, sensor, old["target"], batch=batch,
                      camera_latency=camera_latency, prefetch=prefetch, workers=workers, threads=threads)
    t_load += lr["t_warm"]
    if sensor is not None:
        say(f"sensor: {len(readings)} frames in {lr['cam'].sensor_s:.2f} s")
    new_sensor = {n: np.array([readings[int(f)].q[n] if int(f) in readings else np.nan for f in frames]) for n in joints}
    new_sigma = {n: np.array([readings[int(f)].sigma[n] if int(f) in readings else np.nan for f in frames])
                 for n in joints}
    # 2. a fresh filter and the RTS smoother over the readings, driven by the recorded commands
    t0 = time.perf_counter()
    est, smoothed, smoothed_sigma = _refilter(rec, readings, frames, joints, cfg, calib, recorded)
    t_filter = time.perf_counter() - t0
    loop_commands = {n: (np.array([c[0] for c in s.commands]), np.array([c[1] for c in s.commands]))
                     for n, s in lr["servos"].items()}
    timing = _timing(t, time.perf_counter() - t_wall0, time.process_time() - cpu0, t_load, t_read, t_filter, lr)
    new = {"sensor": new_sensor, "sigma": new_sigma, "estimate": est, "smoothed": smoothed,
           "smoothed_sigma": smoothed_sigma}
    return ReplayResult(str(path), rec.truncated, joints, frames, t, old, new, loop_commands, model_name, timing,
                        notes + lr["events"] + [txt for _lvl, txt in lr["mem"].events], list(rec.lost),
                        list(rec.damaged))


def _import_rerun() -> None:
    try:
        # read_recording imports Rerun on first use (0.8 s on the 2-core machine): an import, once per
        # process like the others above, not part of the replay's work
        import rerun  # noqa: F401
    except ImportError:
        pass  # read_recording says what to do


def _read(path):
    """The recording at ``path``, its image stream, the image frames' numbers and times (s) and
    the joints it names."""
    from rig.errors import RecordingError
    from rig.telemetry import IMAGE_PATH, read_recording

    rec = read_recording(path)
    if IMAGE_PATH not in rec or not len(rec[IMAGE_PATH]):
        raise RecordingError(f"recording {path} has no camera images ({IMAGE_PATH}): nothing to replay; "
                             "record with images on (the loop's log_images)")
    img = rec[IMAGE_PATH]
    frames = np.asarray(img.frames)
    t = np.asarray(img.times, float)
    base = "sensor/q" if "sensor/q" in rec else "estimate/q"
    joints = list(rec[base].names) if base in rec else []
    return rec, img, frames, t, joints


def _sensor(path, rec, model, old: dict, frames: np.ndarray, t: np.ndarray, joints: list[str]):
    """``(sensor, model name, joints, readings, load s)``: the model loaded (its readings are made
    later, in batches, by the replay camera), or without a model the recorded readings filed
    under their frame numbers."""
    from controller.rig_sensor import unread_joints
    from rig.errors import RecordingError

    sensor, t_load, model_name = None, 0.0, None
    readings: dict[int, _Reading] = {}
    if model is not None:
        t_load0 = time.perf_counter()  # the load counts importing the engine with the sensor (once)
        from i2j.sensor import JointSensor

        if hasattr(model, "predict_prepared"):
            # an already loaded sensor (a bench replays one object many times)
            sensor, model_name = model, str(getattr(model, "path", None) or model)
        else:
            sensor, model_name = JointSensor.load(model), str(model)
        t_load = time.perf_counter() - t_load0
        unread = unread_joints(sensor, joints)
        if unread:
            raise RecordingError(f"recording {path} holds joints {joints}; model {model_name} reads {sensor.joints}: "
                                 f"no reading for {unread}; replay with a model trained on this rig's joints")
        joints = list(joints or sensor.joints)
    else:
        if "sensor/q" not in rec:
            raise RecordingError(f"recording {path} has no sensor readings (sensor/q); pass --model to compute them")
        readings = _recorded_readings(old, frames, t, joints)
    if not joints:
        raise RecordingError(f"recording {path} names no joints (no sensor/q or estimate/q)")
    return sensor, model_name, joints, readings, t_load


def _recorded_readings(old: dict, frames: np.ndarray, t: np.ndarray, joints: list[str]) -> dict[int, _Reading]:
    """The recorded readings per frame number (σ 0.05 rad where the recording has none)."""
    readings = {}
    sig = old["sigma"] if old["sigma"] is not None else {n: np.full(len(frames), 0.05) for n in joints}
    for i, f in enumerate(frames):
        q = {n: float(old["sensor"][n][i]) for n in joints}
        s = {n: float(sig[n][i]) for n in joints}
        for n in joints:
            if math.isnan(q[n]) or math.isnan(s[n]):
                # a reading logged without its σ (or a σ without its reading): a run killed between
                # the two writes leaves one; it cannot be weighed, so it is a gap, no information
                q[n] = s[n] = math.nan
        readings[int(f)] = _Reading(float(t[i]), q, s, int(f))
    return readings


def _warm_up(sensor, batch: int, n_frames: int) -> float:
    """One network batch of each size the replay will run (the full batch and the last, shorter
    one): the first call of a shape builds its kernels and a traced form re-specialises; once per
    process, so counted with the model's load, not the replay's work. Returns its seconds."""
    t_w = time.perf_counter()
    h, w = sensor.preprocess.height, sensor.preprocess.width
    for n in sorted({min(batch, n_frames), n_frames % batch} - {0}):
        sensor.predict_prepared(np.zeros((n, h, w, 3), np.uint8))
    return time.perf_counter() - t_w


def _replay_loop(rec, img, frames, t, joints, cfg, calib, recorded, sensor, tg, *, batch, camera_latency, prefetch,
                 workers, threads) -> dict:
    """The recorded image stream through ``build_loop``'s loop on a ``ReplayRig``. Returns the
    loop, its ``RecordingServo`` s, the replay camera, the memory recorder, the loop's events and
    its timings (``t_loop``, ``t_build``, ``t_warm`` s; ``start_frames``; ``net_threads``)."""
    import logging

    from controller.servo_loop import build_loop
    from rig.sim.clock import SimClock

    t0 = time.perf_counter()
    clock = SimClock(realtime=False)
    if len(t):
        clock.sleep_until(float(t[0]) - 1e-6)
    mem = MemoryRecorder()
    cam = BatchedReplayCamera(img, clock, joints, recorded.readings, sensor=sensor, batch=batch,
                              latency=camera_latency, truncated=rec.truncated, prefetch=prefetch, workers=workers)
    rrig = ReplayRig(cfg, joints, cam, clock)
    t_build0 = time.perf_counter()
    loop = build_loop(rrig, recorded, calib=calib, recorder=mem, log_images=False)
    t_build = time.perf_counter() - t_build0  # the gain design: its first run in a process is the slow one
    quiet = logging.getLogger("controller.servo_loop")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # the replayed loop's events are collected, not printed
    threads_before = net_threads = None
    t_warm = 0.0
    if sensor is not None:
        # one network thread, as the live loop (servo_loop.loop_threads): a 2-thread intra-op region
        # stalls whenever the other core is busy, and here the workers (a batch each) keep it busy
        threads_before = sensor.threads
        if threads is not None:
            sensor.set_threads(int(threads))
        net_threads = sensor.threads
        t_warm = _warm_up(sensor, batch, len(frames))
    try:
        events, start_frames = _drive(loop, cam, frames, joints, tg)
    finally:
        quiet.setLevel(level)
        cam.close()
        if threads_before is not None:
            sensor.set_threads(threads_before)
    t_loop = time.perf_counter() - t0 - cam.sensor_s - t_warm  # the warm-up is the load's
    return {"loop": loop, "servos": rrig.servos, "cam": cam, "mem": mem, "events": events, "t_loop": t_loop,
            "t_build": t_build, "t_warm": t_warm, "start_frames": start_frames, "net_threads": net_threads}


def _held(v: np.ndarray) -> np.ndarray:
    """``v`` [N] with each NaN (or inf) replaced by the last finite value before it (NaN before the first)."""
    v = np.asarray(v, dtype=float)
    last = np.maximum.accumulate(np.where(np.isfinite(v), np.arange(len(v)), -1))
    return np.where(last >= 0, v[np.maximum(last, 0)], np.nan)


def _drive(loop, cam, frames, joints: list[str], tg: dict) -> tuple[list[str], int]:
    """Start ``loop`` and step it to the recorded targets ``tg`` (per joint at the image frames,
    rad; held where missing) until the replay camera runs out. Returns the events that ended or interrupted it and the frames it took to
    accept a first reading."""
    from controller.servo_loop import LoopStopped
    from rig.errors import CameraError

    limits = loop.limits
    held = {n: _held(tg[n]) for n in joints}  # the recorded target in force at each frame (NaN before the first)
    events, start_frames = [], 0
    try:
        loop.start()
        start_frames = cam.count  # frames the loop took to accept a first reading (as live)
        while True:
            try:
                # the target in force at the next frame: the recorded one (held where missing)
                i = min(len(frames) - 1, cam.count)
                targets = {n: limits[n].clip(float(held[n][i]) if np.isfinite(held[n][i])
                                             else float(loop.filter.state[0][n])) for n in joints}
                loop.step(targets)
            except LoopStopped as e:
                if e.reason == "camera":
                    break
                events.append(f"frame {loop.frames}: {e}")  # a stale estimate live would have stopped the run
    except (LoopStopped, CameraError) as e:
        events.append(f"loop replay ended early: {e}")
    return events, start_frames


def _recorded_commands(rec, joints: list[str]) -> list[tuple[float, dict]]:
    """The recorded commands as ``(t s, {joint: rad})``, each placed just after its frame's image
    time (a command is sent after its frame's image)."""
    commands = []
    if "command/q" in rec:
        cs = rec["command/q"]
        cols = _col(cs, joints)
        for i in range(len(cs)):
            u = {n: float(cols[n][i]) for n in joints if math.isfinite(cols[n][i])}
            if u and math.isfinite(cs.times[i]):
                commands.append((float(cs.times[i]) + 1e-3, u))
    return commands


def _refilter(rec, readings: dict, frames: np.ndarray, joints: list[str], cfg, calib, sensor):
    """A fresh loop filter (``controller.loop_parts``: the live loop's plants and settings for
    ``sensor``) and the RTS smoother over the readings, driven by the recorded commands told as
    joint goals through a static map refitted from the recording. Returns the filtered estimate,
    the smoothed estimate and its σ per joint at the image frames (rad; NaN where none)."""
    from controller.loop_parts import loop_filter, loop_filter_params, loop_filter_settings, loop_plants
    from estimation.smoother import smooth

    commands = _recorded_commands(rec, joints)
    smap = _static_map(commands, readings, joints)
    commands = [(tc, {n: smap[n][0] + smap[n][1] * v for n, v in u.items()}) for tc, u in commands]
    plants = loop_plants([cfg.joint(n) for n in joints], calib)
    f = loop_filter(joints, plants, sensor)  # as the live loop tuned it
    est = {n: np.full(len(frames), np.nan) for n in joints}
    ms = [readings.get(int(fr)) for fr in frames]
    ci = 0
    for i, m in enumerate(ms):
        if m is None:
            continue
        while ci < len(commands) and commands[ci][0] <= m.t:
            f.command(*commands[ci])
            ci += 1
        f.update(m)
        if f.time is None or m.t > f.time:
            f.predict(m.t)
        q, _qd, _P = f.state
        for n in joints:
            est[n][i] = q[n]
    usable = [m for m in ms if m is not None and all(math.isfinite(v) for v in m.q.values())]
    smoothed = {n: np.full(len(frames), np.nan) for n in joints}
    smoothed_sigma = {n: np.full(len(frames), np.nan) for n in joints}
    if usable:
        sm = smooth(joints, usable, commands, loop_filter_params(plants), **loop_filter_settings(sensor))
        pos = {float(m.t): i for i, m in enumerate(ms) if m is not None}
        idx = np.array([pos.get(float(x), -1) for x in sm.t])
        ok = idx >= 0
        for n in joints:
            smoothed[n][idx[ok]] = np.asarray(sm.q[n])[ok]
            smoothed_sigma[n][idx[ok]] = np.asarray(sm.sigma[n])[ok]
    return est, smoothed, smoothed_sigma


def _timing(t: np.ndarray, wall: float, cpu: float, t_load: float, t_read: float, t_filter: float, lr: dict) -> dict:
    """The summary's timing figures (s; speedup = recording s per s of the replay's own work)."""
    cam = lr["cam"]
    duration = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    work = wall - t_load  # loading (tracing, warming up) a model is once per process, not per frame
    return {"wall_s": wall, "recording_s": duration, "speedup": duration / work if work > 0 else math.inf,
            "model_load_s": t_load, "cpu_s": cpu, "read_s": t_read, "sensor_s": cam.sensor_s,
            "sensor_prepare_s": cam.prepare_s,
            "sensor_prepare_cpu_s": cam.prepare_cpu_s, "sensor_prefetch": cam.prefetch,
            "sensor_workers": cam.workers if cam.prefetch else 0,
            "sensor_threads": lr["net_threads"],
            "filter_s": t_filter, "loop_s": lr["t_loop"], "loop_build_s": lr["t_build"],
            "loop_compute_p50_ms": lr["loop"].timing().get("compute", {}).get("p50_ms"),
            "loop_start_frames": lr["start_frames"]}


def _static_map(commands: list, readings: dict, joints: list[str], rest: float = 0.3) -> dict[str, tuple[float, float]]:
    """Per joint ``(offset rad, gain)`` of ``reading ≈ offset + gain · command``, fitted from the
    frames where the recorded command had held still for ``rest`` s (``controller.static_map``,
    no forgetting). The live loop tells its filter the joint value each command should give (its
    online map, which the recording does not hold); this refits that map from the same data, so
    the replayed filter is told the same kind of goal. A calibrated run's commands are already
    joint values: the fit comes out near (0, 1)."""
    from controller.static_map import StaticMapEstimator

    est = {n: StaticMapEstimator(forget=1.0) for n in joints}
    ts = np.array([c[0] for c in commands])
    ms = sorted(readings.values(), key=lambda m: m.t)
    for m in ms:
        k = int(np.searchsorted(ts, m.t, side="right")) - 1
        if k < 0:
            continue
        u_now = commands[k][1]
        k0 = int(np.searchsorted(ts, m.t - rest, side="right")) - 1
        if k0 < 0:
            continue
        for n in joints:
            if n not in u_now or not all(abs(commands[j][1].get(n, math.nan) - u_now[n]) < 1e-3 for j in range(k0, k + 1)):
                continue
            est[n].add(u_now[n], m.q[n], m.sigma[n])
    return {n: e.estimate for n, e in est.items()}


def write_report(res: ReplayResult, out) -> list[Path]:
    """Plots per joint (old and new estimates, smoothed, sensor, truth; commands recorded and
    replayed), ``summary.json`` and ``README.md`` into the folder ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summ = res.summary()
    written = []
    t = res.t - (res.t[0] if len(res.t) else 0.0)
    for n in res.joints:
        fig, ax = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
        a = ax[0]
        a.plot(t, res.new["sensor"][n], ".", ms=2, alpha=0.5, label="sensor (new)")
        a.plot(t, res.old["estimate"][n], "-", lw=1, label="estimate (recorded)")
        a.plot(t, res.new["estimate"][n], "-", lw=1, label="estimate (replayed filter)")
        a.plot(t, res.new["smoothed"][n], "-", lw=1, label="RTS smoothed")
        if res.old.get("truth") is not None:
            a.plot(t, res.old["truth"][n], "k-", lw=0.7, label="truth")
        a.set_ylabel(f"{n} (rad)")
        a.legend(fontsize=7, ncol=3)
        js = summ["joints"][n]
        a.set_title(f"joint {n}: rmse old {js.get('rmse_old')}, new {js.get('rmse_new')}, smoothed {js.get('rmse_smoothed')}"
                    if js.get("rmse_old") is not None else f"joint {n} (no truth recorded)", fontsize=9)
        a = ax[1]
        if res.old.get("truth") is not None:
            tr = res.old["truth"][n]
            for k, lab in (("estimate", "recorded"),):
                a.plot(t, res.old[k][n] - tr, lw=0.8, label=f"estimate − truth ({lab})")
            a.plot(t, res.new["estimate"][n] - tr, lw=0.8, label="estimate − truth (replayed)")
            a.plot(t, res.new["smoothed"][n] - tr, lw=0.8, label="smoothed − truth")
            a.fill_between(t, -2 * res.new["smoothed_sigma"][n], 2 * res.new["smoothed_sigma"][n], alpha=0.2,
                           label="±2σ smoothed")
            a.legend(fontsize=7, ncol=2)
        a.set_ylabel("error (rad)")
        a = ax[2]
        a.step(t, res.old["command"][n], where="post", lw=1, label="command (recorded)")
        tc, qc = res.loop_commands.get(n, (np.zeros(0), np.zeros(0)))
        if len(tc):
            a.step(tc - (res.t[0] if len(res.t) else 0.0), qc, where="post", lw=1, ls="--", label="command (replayed loop)")
        a.plot(t, res.old["target"][n], "k:", lw=1, label="target")
        a.set_ylabel("rad")
        a.set_xlabel("t (s)")
        a.legend(fontsize=7)
        fig.tight_layout()
        p = out / f"replay_{n}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)
    (out / "summary.json").write_text(json.dumps(summ, indent=1, default=lambda x: None))
    written.append(out / "summary.json")
    lines = [f"# Replay of {Path(res.path).name}", "",
             f"{summ['frames']} frames, model: {summ['model']}, {summ['speedup']:.1f}× real time "
             f"({summ['wall_s']:.2f} s for {summ['recording_s']:.2f} s of recording)."]
    if res.truncated:
        lines += ["", f"**Truncated:** {summ['note']}."]
    if res.lost:
        lines += ["", f"**Damaged:** {summ['lost_note']}."]
    lines += ["", "| joint | rmse old | rmse new | rmse smoothed | command rms diff |", "|---|---|---|---|---|"]
    fmt = lambda v: "–" if v is None else f"{v:.4f}"
    for n, js in summ["joints"].items():
        lines.append(f"| {n} | {fmt(js.get('rmse_old'))} | {fmt(js.get('rmse_new'))} | {fmt(js.get('rmse_smoothed'))} "
                     f"| {fmt(js.get('command_rms_diff'))} |")
    if res.events:
        lines += ["", "Events of the replayed loop:", ""] + [f"- {e}" for e in res.events[:20]]
    (out / "README.md").write_text("\n".join(lines) + "\n")
    written.append(out / "README.md")
    return written
