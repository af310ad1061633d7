"""Faults injected into a hardware-in-the-loop rig while a command runs (``--inject KIND@SECONDS[:ARGS]``).

As PX4's ``failure`` command, a fault is part of the running system, so every fault can be
rehearsed on the emulated rig exactly as it would be met, and the tests drive the same option as
users. SECONDS count from the moment the rig is opened (wall clock). The kinds:

    silent@T:JOINT[,N]       the joint's servo sends no status packet for its next N replies (default:
                             none from then on); the driver tries each transaction 3 times
    error_bits@T:JOINT[,B]   the servo reports error bits B (default 32, overload; Protocol 2.0: the
                             alert bit with hardware_error_status = B) from then on; bits its
                             ``shutdown`` register selects (overload, overheating) cut its torque
    checksum@T:JOINT[,N]     the servo's next N status packets (default 3) carry a wrong checksum/CRC
    unplug@T                 every emulated bus hangs up and its pseudo-terminal is gone (the adapter pulled)
    stall@T:S                the camera delivers no frame for S s
    frozen@T:S               the camera delivers the same frame again for S s
    slow@T:S[,D]             each sensor reading takes S s longer, for D s (default: to the end)
    nan@T[:D]                the sensor's readings are NaN for D s (default: to the end)

The bus faults act on the emulator (``rig.sim.dynamixel_emulator``) at their time, from a timer
thread; the camera faults wrap the rig's camera (:class:`FaultyCamera`); the sensor faults are
windows that the controller's sensor wrapper (``controller.sensor_faults``) reads, as the rig
cannot touch the sensor. One plan is made active for a whole command by the command line
(:func:`active`), and every rig the command opens runs it (:func:`rig.assembly.open_rig`).
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from dataclasses import dataclass, field

from rig.camera import takes_timeout
from rig.errors import FaultError, FrameTimeout

log = logging.getLogger(__name__)

BUS_KINDS = ("silent", "error_bits", "checksum", "unplug")
CAMERA_KINDS = ("stall", "frozen")
SENSOR_KINDS = ("slow", "nan")
KINDS = BUS_KINDS + CAMERA_KINDS + SENSOR_KINDS
_USAGE = ("silent@T:JOINT[,N] | error_bits@T:JOINT[,BITS] | checksum@T:JOINT[,N] | unplug@T | stall@T:S | "
          "frozen@T:S | slow@T:S[,D] | nan@T[:D]  (T, S, D in seconds)")


@dataclass(frozen=True)
class Fault:
    """One fault: ``kind`` at ``at`` s after the rig opens; ``joint``, ``count``, ``bits``,
    ``seconds`` (a camera stall's or a slow reading's length) and ``duration`` where the kind has them."""

    kind: str
    at: float
    joint: str | None = None
    count: int | None = None
    bits: int | None = None
    seconds: float | None = None
    duration: float = math.inf
    text: str = ""

    def window(self) -> tuple[float, float]:
        """When it acts, s after the rig opens (camera and sensor faults)."""
        length = self.seconds if self.kind in CAMERA_KINDS else self.duration
        return self.at, self.at + (length if length is not None else math.inf)


def _number(text: str, what: str, fault: str, kind: type = float, minimum: float = 0.0):
    try:
        v = kind(text)
    except ValueError:
        raise FaultError(f"--inject {fault!r}: {what} {text!r} is not a number; write {_USAGE}") from None
    if not (math.isfinite(v) and v >= minimum):
        raise FaultError(f"--inject {fault!r}: {what} {text!r} must be ≥ {minimum:g}")
    return v


def parse_fault(text: str) -> Fault:
    """``KIND@SECONDS[:ARGS]`` → :class:`Fault`; :class:`FaultError` (exit status 2) when malformed."""
    head, _, args = str(text).strip().partition(":")
    kind, at_sign, at = head.partition("@")
    kind = kind.strip().lower().replace("-", "_")
    if kind not in KINDS or not at_sign:
        raise FaultError(f"--inject {text!r}: write KIND@SECONDS[:ARGS], one of {_USAGE}")
    at_s = _number(at, "SECONDS", text)
    parts = [a.strip() for a in args.split(",")] if args.strip() else []
    if kind in ("silent", "error_bits", "checksum"):
        if not parts or not parts[0]:
            raise FaultError(f"--inject {text!r}: {kind} needs the joint: {kind}@{at}:JOINT")
        extra = parts[1] if len(parts) > 1 else None
        if len(parts) > 2:
            raise FaultError(f"--inject {text!r}: too many arguments; write {_USAGE}")
        if kind == "error_bits":
            bits = 32 if extra is None else int(_number(extra, "BITS", text, int, 1))
            if bits > 0x7F:
                raise FaultError(f"--inject {text!r}: BITS {bits} must fit the 7 error bits (1..127)")
            return Fault(kind, at_s, joint=parts[0], bits=bits, text=text)
        default = 3 if kind == "checksum" else None
        count = default if extra is None else int(_number(extra, "N", text, int, 1))
        return Fault(kind, at_s, joint=parts[0], count=count, text=text)
    if kind == "unplug":
        if parts:
            raise FaultError(f"--inject {text!r}: unplug takes no arguments (every emulated bus goes)")
        return Fault(kind, at_s, text=text)
    if kind in CAMERA_KINDS:
        if len(parts) != 1:
            raise FaultError(f"--inject {text!r}: {kind} needs its length: {kind}@{at}:SECONDS")
        return Fault(kind, at_s, seconds=_number(parts[0], "SECONDS", text), text=text)
    if kind == "slow":
        if not 1 <= len(parts) <= 2:
            raise FaultError(f"--inject {text!r}: write slow@{at}:SECONDS[,DURATION]")
        dur = _number(parts[1], "DURATION", text) if len(parts) == 2 else math.inf
        return Fault(kind, at_s, seconds=_number(parts[0], "SECONDS", text), duration=dur, text=text)
    if len(parts) > 1:
        raise FaultError(f"--inject {text!r}: write nan@{at}[:DURATION]")
    return Fault(kind, at_s, duration=_number(parts[0], "DURATION", text) if parts else math.inf, text=text)


@dataclass
class FaultPlan:
    """The faults of one command, parsed (:meth:`parse`); :meth:`start` runs them on an open rig."""

    faults: list[Fault] = field(default_factory=list)

    @classmethod
    def parse(cls, texts) -> "FaultPlan":
        return cls([parse_fault(t) for t in (texts or [])])

    def start(self, emulated) -> "FaultSchedule":
        return FaultSchedule(self.faults, emulated)

    def check_rig(self, cfg) -> None:
        """``FaultError`` (exit status 2) where the plan has faults and rig ``cfg``
        (``rig.rigfile.RigConfig``) is not a hardware-in-the-loop one: the one check, made by
        ``rig.assembly.open_rig`` (the library's boundary) and by the command line before it runs
        anything (a command that opens no rig would otherwise ignore ``--inject``)."""
        if self.faults and not cfg.is_hil:
            raise FaultError(f"--inject needs a hardware-in-the-loop rig (--rig hil, or joints with servo = "
                             f"\"emulated\"); {cfg.path} has none")


class FaultSchedule:
    """A plan running on one rig: bus faults fired from timer threads, camera and sensor windows.

    ``origin`` is the ``time.monotonic()`` at start; ``fired`` lists ``(time.monotonic(), Fault)``
    for each bus fault as it acted (the onset a test measures a bound from).
    """

    def __init__(self, faults: list[Fault], emulated) -> None:
        self.faults, self.emulated = list(faults), emulated
        self.origin = time.monotonic()
        self.fired: list[tuple[float, Fault]] = []
        self._timers: list[threading.Timer] = []
        for f in self.faults:
            if f.kind in BUS_KINDS:
                if f.joint is not None and (emulated is None or f.joint not in emulated.ids):
                    names = sorted(emulated.ids) if emulated is not None else []
                    raise FaultError(f"--inject {f.text!r}: no emulated joint {f.joint!r}; the rig's are {names}")
                t = threading.Timer(max(0.0, f.at), self._fire, args=(f,))
                t.daemon = True
                t.name = f"fault {f.text}"
                self._timers.append(t)
        for t in self._timers:
            t.start()

    def now(self) -> float:
        """s since the plan started."""
        return time.monotonic() - self.origin

    def active(self, kinds, now: float | None = None) -> Fault | None:
        """The first fault of ``kinds`` whose window holds ``now`` (s since start), or None."""
        now = self.now() if now is None else now
        for f in self.faults:
            if f.kind in kinds:
                lo, hi = f.window()
                if lo <= now < hi:
                    return f
        return None

    def has(self, kinds) -> bool:
        return any(f.kind in kinds for f in self.faults)

    def _fire(self, f: Fault) -> None:
        self.fired.append((time.monotonic(), f))  # the onset: before the fault acts
        try:
            if f.kind == "unplug":
                for emu in list(self.emulated.emulators.values()):
                    emu.unplug()
            else:
                emu, id = self.emulated.ids[f.joint]
                if f.kind == "silent":
                    emu.inject(id, "no_reply", count=f.count)
                elif f.kind == "checksum":
                    emu.inject(id, "bad_checksum", count=f.count)
                else:
                    emu.inject(id, "error_bits", bits=int(f.bits))
            log.info("fault injected: %s", f.text)
        except Exception as e:  # a fault that cannot act is reported, the command goes on
            log.warning("fault %s could not act: %s", f.text, e)

    def wrap_camera(self, camera):
        """The rig's camera, behind :class:`FaultyCamera` where the plan has camera faults."""
        return FaultyCamera(camera, self) if self.has(CAMERA_KINDS) else camera

    def cancel(self) -> None:
        for t in self._timers:
            t.cancel()


class FaultyCamera:
    """A camera that stalls (``stall``: no frame, ``read`` waits as a stalled device does, or
    raises :class:`rig.errors.FrameTimeout` at the reader's ``timeout``) or freezes (``frozen``: the
    last frame again, at the camera's rate) in the plan's windows; otherwise the camera itself."""

    def __init__(self, camera, schedule: FaultSchedule) -> None:
        self.camera, self.schedule = camera, schedule
        self._timeout_ok = takes_timeout(camera)  # whether the reader's timeout can be passed on
        self._last = None
        self.stats = {"stalled_reads": 0, "frozen_frames": 0}

    def __getattr__(self, name):
        if name == "camera":  # not yet set (copy, pickle): no recursion
            raise AttributeError(name)
        return getattr(self.camera, name)

    def read(self, timeout: float | None = None):
        start = time.monotonic()
        stall = self.schedule.active(("stall",))
        if stall is not None:
            end = self.schedule.origin + stall.window()[1]
            wait = end - start if timeout is None else min(end - start, float(timeout))
            time.sleep(max(0.0, wait))
            if time.monotonic() < end - 1e-4:
                self.stats["stalled_reads"] += 1
                raise FrameTimeout(f"camera: no frame for {time.monotonic() - start:.3f} s (stalled)")
        if timeout is None or not self._timeout_ok:
            frame = self.camera.read()
        else:
            frame = self.camera.read(timeout=max(0.0, timeout - (time.monotonic() - start)))
        if self.schedule.active(("frozen",)) is not None and self._last is not None:
            self.stats["frozen_frames"] += 1
            return self._last  # the same frame again, paced by the camera's own rate
        self._last = frame
        return frame

    def close(self) -> None:
        self.camera.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_ACTIVE: list[FaultPlan] = []


@contextlib.contextmanager
def active(plan: FaultPlan | None):
    """Make ``plan`` the one every rig opened meanwhile runs (the command line's ``--inject``)."""
    if plan is None or not plan.faults:
        yield
        return
    _ACTIVE.append(plan)
    try:
        yield
    finally:
        _ACTIVE.remove(plan)


def active_plan() -> FaultPlan | None:
    return _ACTIVE[-1] if _ACTIVE else None


__all__ = ["BUS_KINDS", "CAMERA_KINDS", "SENSOR_KINDS", "KINDS", "Fault", "FaultError", "FaultPlan", "FaultSchedule",
           "FaultyCamera", "active", "active_plan", "parse_fault"]
