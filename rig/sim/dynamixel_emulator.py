"""An emulated Dynamixel bus on a pseudo-terminal: the real SDK talks to it as to a U2D2.

The emulator opens a pseudo-terminal (``os.openpty``), puts it in raw mode, keeps the slave end open
(so the master does not see a hang-up when a client closes and reopens the port) and answers on the
master end from a background thread, or, for a driver in this process that writes through
:meth:`DynamixelEmulator.answer` (``rig.sim.hil``), in the driver's own thread. ``emulator.port``
is the device path to hand to the SDK or to ``DynamixelBus``. It speaks Protocol 1.0 (AX-12A) and
Protocol 2.0 (XL430/XM430, CRC-16 and byte stuffing), recognised per packet from its header: ping,
read, write, sync write, and Protocol 2.0 sync read. Each servo keeps a control table
(``rig.dynamixel_tables``) with factory defaults and moves toward its goal at its speed (AX-12A
``moving_speed``, X-series ``profile_velocity``; 0 means the model's top speed), in real time
(``time.monotonic``).

Faults are injected per servo with :meth:`DynamixelEmulator.inject`: ``"no_reply"`` (silent),
``"bad_checksum"`` (status packet with a wrong checksum/CRC), ``"error_bits"`` (Protocol 1.0 status
error bits such as 4 = overheating; Protocol 2.0 alert bit with ``hardware_error_status`` = bits).
Error bits that the servo's ``shutdown`` register selects (factory default: overheating and
overload) cut the servo's torque, as a real servo's alarm shutdown does. :meth:`DynamixelEmulator.unplug`
hangs the pseudo-terminal up and removes it (the adapter pulled out).

Each servo keeps ``torque_log``, ``[(time.monotonic(), 0|1, cause)]``, its own record of when torque
went on and off; with the environment variable ``I2J_HIL_RECORD`` set to a file path, every emulator
also appends that record and its faults there as JSON lines (``{"t", "port", "id", "torque",
"cause"}``; ``time.monotonic`` is the machine's, so a test in another process can compare times).

Optional physics: an :class:`EmulatedServo` may be given ``physics``, any object with
``goal(ticks, now)`` and ``position(now) -> ticks``; :class:`SimServoPhysics` wraps a
``rig.sim.SimServo`` (duck-typed: ``command(q)``, ``true_q``) so the emulated servo follows the
simulated joint's imperfections. Without it the servo moves at constant speed.
"""

from __future__ import annotations

import fcntl
import json
import logging
import math
import os
import select
import struct
import termios
import threading
import time
from typing import Any, Protocol

from rig.sim.pty_device import PtyDevice
from rig.dynamixel_tables import (
    MODELS, P2_ALERT, X_MODE_EXTENDED_POSITION, X_MODE_POSITION, X_MODE_VELOCITY, Register, model_spec,
)

log = logging.getLogger(__name__)

FAULT_KINDS = ("no_reply", "bad_checksum", "error_bits")

# Instructions (both protocols share the numbers).
PING, READ, WRITE, REG_WRITE, ACTION, SYNC_READ, SYNC_WRITE = 1, 2, 3, 4, 5, 0x82, 0x83
BROADCAST = 0xFE
# Protocol 1.0 status error bits; Protocol 2.0 error numbers.
P1_ANGLE, P1_RANGE, P1_CHECKSUM, P1_INSTRUCTION = 2, 8, 16, 64
P2_INSTRUCTION, P2_CRC, P2_DATA_LIMIT, P2_ACCESS = 2, 3, 6, 7


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x8005) if c & 0x8000 else (c << 1)
            c &= 0xFFFF
        table.append(c)
    return table


_CRC = _crc_table()


def crc16(data: bytes | bytearray) -> int:
    """Protocol 2.0's CRC-16 (polynomial 0x8005, not reflected, initial value 0)."""
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ _CRC[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def _stuff(body: bytes) -> bytes:
    """Insert 0xFD after every FF FF FD inside a Protocol 2.0 packet body (instruction onward)."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def _unstuff(body: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if body[i] == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF \
                and i + 1 < len(body) and body[i + 1] == 0xFD:
            i += 1  # skip the stuffed byte
        i += 1
    return bytes(out)


class ServoPhysics(Protocol):
    def goal(self, ticks: float, now: float) -> None: ...
    def position(self, now: float) -> float: ...


class SimServoPhysics:
    """Let an emulated servo follow a ``rig.sim.SimServo`` (dead time, lag, dead band, backlash...).

    ``rad_per_tick``/``zero_tick`` are the joint's, as in the rig file: goal ticks become a joint
    command ``(ticks - zero_tick) * rad_per_tick`` rad, and the SimServo's motor position (what an
    encoder sees, not the hidden truth) becomes the reported position. :meth:`true_q` gives the truth
    (for the simulated camera). The SimServo's clock should run in real time
    (``SimClock(realtime=True)``): the emulator lives in real time.
    """

    def __init__(self, sim_servo: Any, rad_per_tick: float, zero_tick: float):
        self.sim, self.rad_per_tick, self.zero_tick = sim_servo, rad_per_tick, zero_tick
        # the emulator's thread moves the servo, the camera's reader films it: one at a time
        self._lock = threading.Lock()

    def goal(self, ticks: float, now: float) -> None:
        q = (ticks - self.zero_tick) * self.rad_per_tick
        joint = getattr(self.sim, "joint", None)
        if joint is not None:
            # a goal rounded to whole ticks may land a fraction of a tick past a joint limit: the
            # servo's own limits are in ticks, so that half tick is inside them
            step = abs(self.rad_per_tick)
            if joint.min - step <= q < joint.min:
                q = joint.min
            elif joint.max < q <= joint.max + step:
                q = joint.max
        with self._lock:
            self.sim.command(q)

    def torque(self, on: bool) -> None:
        """Torque off: the motor stops where it is (limp); on: it holds where it stands."""
        with self._lock:
            self.sim.torque(on)

    def position(self, now: float) -> float:
        with self._lock:
            return self.zero_tick + float(self.sim.position) / self.rad_per_tick

    def true_q(self) -> float:
        with self._lock:
            return float(self.sim.true_q)


class EmulatedServo:
    """One emulated servo: a control table and a shaft.

    Args:
        id: bus id, 0..252.
        model: ``"ax-12a"`` | ``"xl430"`` | ``"xm430"``.
        position: initial shaft position, ticks (default: mid-range 512 for the AX-12A, 2048 for X).
        model_number: override the model number the servo reports (to emulate a wrong model).
        physics: optional :class:`ServoPhysics` replacing the constant-speed motion.
    """

    def __init__(self, id: int, model: str = "ax-12a", *, position: float | None = None,
                 model_number: int | None = None, physics: ServoPhysics | None = None):
        self.id = id
        self.spec = model_spec(model)
        self.protocol = self.spec.protocol
        self.physics = physics
        self.mem = bytearray(256)
        self._defaults(model_number if model_number is not None else self.spec.model_numbers[0])
        self.pos = float(position if position is not None else (512 if self.protocol == 1.0 else 2048))
        self.set("goal_position", int(round(self.pos)))
        self._t = time.monotonic()
        self.writes: list[tuple[str, int]] = []   # (register, value) history, for tests and debugging
        self.write_times: list[float] = []        # time.monotonic() of each entry of ``writes``
        self.torque_log: list[tuple[float, int, str]] = []  # (time.monotonic(), 0|1, cause): the servo's own record
        self.on_torque = None                     # callback(servo, value, cause) of the bus (its record file)
        self.status_error = 0                     # Protocol 1.0 persistent error bits (injected)
        self._sync()

    def set_torque(self, on: bool, cause: str) -> None:
        """Torque on or off (a write, a goal on an AX-12A, an alarm shutdown); logged with its time."""
        value = 1 if on else 0
        if on and self.status_error & self.get("shutdown"):
            return  # in alarm shutdown: the servo stays limp until it is rebooted (power cycle)
        if self.get("torque_enable") != value:
            self.set("torque_enable", value)
            self.torque_log.append((time.monotonic(), value, cause))
            if self.physics is not None and hasattr(self.physics, "torque"):
                self.physics.torque(bool(on))
            if self.on_torque is not None:
                self.on_torque(self, value, cause)
        if not on:
            self.set("goal_position", int(round(self.pos)))

    def alarm(self, bits: int) -> None:
        """Error ``bits`` raised: where the ``shutdown`` register selects them, torque off (alarm shutdown)."""
        if bits & self.get("shutdown"):
            self.step()
            self.set_torque(False, f"alarm shutdown (error bits 0x{bits:02x})")

    # -- the control table
    def _reg(self, name: str) -> Register:
        return self.spec.register(name)

    def get(self, name: str) -> int:
        r = self._reg(name)
        raw = int.from_bytes(self.mem[r.address:r.address + r.size], "little")
        if r.signed and raw >= 1 << (8 * r.size - 1):
            raw -= 1 << (8 * r.size)
        return raw

    def set(self, name: str, value: int) -> None:
        r = self._reg(name)
        self.mem[r.address:r.address + r.size] = (int(value) & ((1 << (8 * r.size)) - 1)).to_bytes(r.size, "little")

    def _defaults(self, model_number: int) -> None:
        self.set("model_number", model_number)
        self.set("id", self.id)
        self.set("status_return_level", 2)
        if self.protocol == 1.0:
            for k, v in (("firmware_version", 24), ("baud_rate", 1), ("return_delay_time", 250), ("cw_angle_limit", 0),
                         ("ccw_angle_limit", 1023), ("temperature_limit", 70), ("min_voltage_limit", 60),
                         ("max_voltage_limit", 140), ("max_torque", 1023), ("alarm_led", 36), ("shutdown", 36),
                         ("torque_limit", 1023), ("present_voltage", 120), ("present_temperature", 30),
                         ("cw_compliance_margin", 1), ("ccw_compliance_margin", 1), ("cw_compliance_slope", 32),
                         ("ccw_compliance_slope", 32), ("punch", 32)):
                self.set(k, v)
        else:
            for k, v in (("firmware_version", 45), ("baud_rate", 1), ("return_delay_time", 250),
                         ("operating_mode", X_MODE_POSITION), ("protocol_type", 2), ("moving_threshold", 10),
                         ("temperature_limit", 72), ("max_voltage_limit", 140), ("min_voltage_limit", 60),
                         ("pwm_limit", 885), ("velocity_limit", 265 if self.spec.name == "xl430" else 200),
                         ("max_position_limit", 4095), ("min_position_limit", 0), ("shutdown", 52),
                         ("position_p_gain", 640), ("velocity_i_gain", 1000), ("velocity_p_gain", 100),
                         ("present_input_voltage", 120), ("present_temperature", 30)):
                self.set(k, v)

    # -- motion
    def _wheel(self) -> bool:
        if self.protocol == 1.0:
            return self.get("cw_angle_limit") == 0 and self.get("ccw_angle_limit") == 0
        return self.get("operating_mode") == X_MODE_VELOCITY

    def speed_ticks(self) -> float:
        """Speed toward the goal in position mode, ticks/s."""
        spec = self.spec
        if self.protocol == 1.0:
            units = self.get("moving_speed") & 0x3FF
        else:
            units = self.get("profile_velocity") or self.get("velocity_limit")
        rad_s = min(spec.max_speed, units * spec.speed_unit) if units else spec.max_speed
        return rad_s / spec.rad_per_tick

    def step(self, now: float | None = None) -> None:
        """Advance the shaft to ``now`` (s, monotonic)."""
        now = time.monotonic() if now is None else now
        dt, self._t = max(0.0, now - self._t), now
        torque = self.get("torque_enable") == 1
        velocity = 0.0
        if self.physics is not None:
            new = float(self.physics.position(now))
            velocity = (new - self.pos) / dt if dt > 0 else 0.0
            self.pos = new
        elif torque and self._wheel():
            if self.protocol == 1.0:
                raw = self.get("moving_speed")
                units = (raw & 0x3FF) * (-1 if raw & 0x400 else 1)
            else:
                units = self.get("goal_velocity")
            velocity = units * self.spec.speed_unit / self.spec.rad_per_tick
            self.pos = (self.pos + velocity * dt) % self.spec.ticks_per_rev if self.protocol == 1.0 \
                else self.pos + velocity * dt
        elif torque:
            err = self.get("goal_position") - self.pos
            v = self.speed_ticks()
            move = math.copysign(min(abs(err), v * dt), err)
            self.pos += move
            velocity = move / dt if dt > 0 else 0.0
        self._sync(velocity)

    def _sync(self, velocity_ticks: float = 0.0) -> None:
        moving = abs(velocity_ticks) > 1e-6
        if self.protocol == 1.0:
            self.set("present_position", min(1023, max(0, int(round(self.pos)))))
            mag = min(1023, int(abs(velocity_ticks) * self.spec.rad_per_tick / self.spec.speed_unit))
            self.set("present_speed", mag | (0x400 if velocity_ticks < 0 else 0))
        else:
            self.set("present_position", int(round(self.pos)))
            self.set("present_velocity", int(velocity_ticks * self.spec.rad_per_tick / self.spec.speed_unit))
        self.set("moving", 1 if moving else 0)

    # -- instructions
    def read(self, address: int, length: int) -> bytes:
        self.step()
        return bytes(self.mem[address:address + length])

    def _names_at(self, address: int, length: int) -> list[tuple[str, Register]]:
        return [(n, r) for n, r in self.spec.table.items()
                if address <= r.address < address + length]

    def write(self, address: int, data: bytes) -> int:
        """Apply a write; returns the protocol's error (P1 bits / P2 error number), 0 when accepted."""
        self.step()
        regs = self._names_at(address, len(data))
        if not regs or address + len(data) > 256:
            return P1_RANGE if self.protocol == 1.0 else P2_ACCESS
        torque = self.get("torque_enable") == 1
        for name, r in regs:
            if r.area == "ro":
                return P1_RANGE if self.protocol == 1.0 else P2_ACCESS
            if r.area == "eeprom" and torque and self.protocol == 2.0:
                return P2_ACCESS  # X-series: EEPROM is locked while torque is on
        new = bytearray(self.mem)
        new[address:address + len(data)] = data
        values = {}
        for name, r in regs:
            raw = int.from_bytes(new[r.address:r.address + r.size], "little")
            if r.signed and raw >= 1 << (8 * r.size - 1):
                raw -= 1 << (8 * r.size)
            values[name] = raw
        if "goal_position" in values:
            g = values["goal_position"]
            if self.protocol == 1.0:
                if not self._wheel() and not self.get("cw_angle_limit") <= g <= self.get("ccw_angle_limit"):
                    return P1_ANGLE
            else:
                mode = self.get("operating_mode")
                if mode == X_MODE_POSITION and not self.get("min_position_limit") <= g <= self.get("max_position_limit"):
                    return P2_DATA_LIMIT
                if mode == X_MODE_EXTENDED_POSITION and not -1_048_575 <= g <= 1_048_575:
                    return P2_DATA_LIMIT
        if self.protocol == 1.0 and any(v > 1023 for n, v in values.items()
                                        if n in ("goal_position", "torque_limit", "cw_angle_limit", "ccw_angle_limit")):
            return P1_RANGE
        if "goal_position" in values and self.physics is not None and (self.protocol == 1.0 or torque):
            try:
                self.physics.goal(values["goal_position"], time.monotonic())
            except Exception as e:  # the simulated joint refuses (its limits): the servo's limit error
                log.debug("servo %d: physics refused goal %d: %s", self.id, values["goal_position"], e)
                return P1_ANGLE if self.protocol == 1.0 else P2_DATA_LIMIT
        torque_was = self.get("torque_enable")
        new[self._reg("torque_enable").address] = torque_was  # torque changes go through set_torque
        self.mem[:] = new
        for name, v in values.items():
            self.writes.append((name, v))
            self.write_times.append(time.monotonic())
        if "torque_enable" in values:
            self.set_torque(bool(values["torque_enable"]), "write")
        if "goal_position" in values and self.protocol == 1.0:
            self.set_torque(True, "goal")  # an AX-12A enables torque when it gets a goal
        return 0


class DynamixelEmulator(PtyDevice):
    """Emulated servos behind one pseudo-terminal.

    Args:
        servos: the servos on the bus (:class:`EmulatedServo`), or ``(id, model)`` pairs.
        reply_delay: s to wait before each status packet (a real AX-12A waits ``2 µs × return_delay_time``).

    Use as a context manager, or call :meth:`close`. ``port`` is the device path for the SDK.
    """

    def __init__(self, servos: list[EmulatedServo | tuple[int, str]] = (), *, reply_delay: float = 0.0):
        self.servos: dict[int, EmulatedServo] = {}
        for s in servos:
            self.add(s if isinstance(s, EmulatedServo) else EmulatedServo(s[0], s[1]))
        self.reply_delay = reply_delay
        self._faults: dict[int, list[dict]] = {}
        self._lock = threading.RLock()
        self.packets = 0            # instruction packets received
        self.bad_packets = 0        # instruction packets with a wrong checksum
        self.sent = 0               # bytes of status packets written
        self._serving = threading.Lock()  # one reader of the master end: the thread or answer()
        self._buf, self._since = bytearray(), time.monotonic()  # bytes read, not yet handled
        self._mute = False  # status packets not sent (answer(): the packets before the driver's)
        self._record_path = os.environ.get("I2J_HIL_RECORD") or None
        super().__init__("dxl-emulator")
        for srv in self.servos.values():
            srv.on_torque = self._record_torque

    # -- the record file (I2J_HIL_RECORD)
    def record(self, **entry) -> None:
        """Append one JSON line to the record file, where there is one (see the module docstring)."""
        if not self._record_path:
            return
        try:
            with open(self._record_path, "a") as f:
                f.write(json.dumps({"t": time.monotonic(), "port": self.port, **entry}) + "\n")
        except OSError as e:  # the record is for tests and post-mortems; never stop the bus for it
            log.debug("dynamixel emulator: record file %s: %s", self._record_path, e)

    def _record_torque(self, servo: "EmulatedServo", value: int, cause: str) -> None:
        self.record(id=servo.id, torque=value, cause=cause)

    def unplug(self) -> None:
        """The adapter pulled out: the pseudo-terminal hangs up (its master end is closed) and is gone."""
        self.record(fault="unplug")
        self.hang_up()  # the hang-up first (the driver sees it at once), then the answering thread goes
        self.close()

    # -- setup and inspection
    def add(self, servo: EmulatedServo) -> EmulatedServo:
        self.servos[servo.id] = servo
        if hasattr(self, "_record_path"):
            servo.on_torque = self._record_torque
        return servo

    def remove(self, id: int) -> None:
        """Unplug a servo: it stops answering."""
        self.servos.pop(id, None)

    def servo(self, id: int) -> EmulatedServo:
        return self.servos[id]

    def inject(self, id: int, kind: str, *, count: int | None = None, bits: int = 4) -> None:
        """Make servo ``id`` misbehave on its next ``count`` status packets (None: until cleared).

        ``kind``: ``"no_reply"``, ``"bad_checksum"`` or ``"error_bits"`` (``bits``: Protocol 1.0
        status bits, 4 = overheating; Protocol 2.0 ``hardware_error_status`` bits, 4 = overheating).
        """
        if kind not in FAULT_KINDS:
            raise ValueError(f"fault kind {kind!r}; choose one of {FAULT_KINDS}")
        with self._lock:
            self._faults.setdefault(id, []).append({"kind": kind, "count": count, "bits": bits})
            self.record(id=id, fault=kind, count=count, bits=bits if kind == "error_bits" else None)
            if kind == "error_bits" and id in self.servos:
                s = self.servos[id]
                s.status_error = bits  # both protocols: what the alarm shutdown reads
                if s.protocol == 2.0:
                    s.set("hardware_error_status", bits)
                s.alarm(bits)

    def clear_faults(self, id: int | None = None) -> None:
        with self._lock:
            for i in ([id] if id is not None else list(self._faults)):
                self._faults.pop(i, None)
                if i in self.servos:
                    self.servos[i].status_error = 0
                    if self.servos[i].protocol == 2.0:
                        self.servos[i].set("hardware_error_status", 0)

    def _take_fault(self, id: int) -> dict | None:
        faults = self._faults.get(id)
        if not faults:
            return None
        f = faults[0]
        if f["count"] is not None:
            f["count"] -= 1
            if f["count"] <= 0:
                faults.pop(0)
                if f["kind"] == "error_bits" and not any(g["kind"] == "error_bits" for g in faults):
                    s = self.servos.get(id)
                    if s is not None:
                        s.status_error = 0
                        if s.protocol == 2.0:
                            s.set("hardware_error_status", 0)
        return f

    # -- the serial side
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                select.select([self._master], [], [], 0.05)
                with self._serving:  # answer() may have read it meanwhile: read what is there now
                    self._read_ready(0.0)
                    self._drain()
            except (OSError, ValueError):
                return

    def _read_ready(self, wait: float) -> int:
        """Read what the master end holds, waiting at most ``wait`` s for something; bytes read."""
        r, _, _ = select.select([self._master], [], [], wait)
        if not r:
            return 0
        chunk = os.read(self._master, 4096)
        if not self._buf:
            self._since = time.monotonic()
        self._buf.extend(chunk)
        return len(chunk)

    def _drain(self) -> None:
        """Handle every whole packet read so far."""
        buf = self._buf
        while buf:
            try:
                used = self._parse(buf)
            except Exception:  # a bug in one packet's handling must not silence the whole bus
                log.exception("dynamixel emulator %s: packet handling failed; dropping it", self.port)
                used = len(buf)
            if used == 0:
                # An incomplete packet that never completes is line noise: drop a byte after 0.1 s.
                if time.monotonic() - self._since > 0.1:
                    del buf[0]
                    self._since = time.monotonic()
                    continue
                break
            del buf[:used]
            self._since = time.monotonic()

    def _handle_stale(self) -> None:
        """Handle the packets written before this one and not read yet (a writer that did not go
        through :meth:`answer`), their status packets not sent: a servo would have answered them
        before the driver cleared its input for this packet, so they cannot pass for its answer."""
        self._mute = True
        try:
            while self._read_ready(0.0):
                pass
            self._drain()
        finally:
            self._mute = False

    def answer(self, write, reader_fd: int, timeout: float = 1.0) -> int:
        """Write an instruction packet (``write()``, the driver's own write to the port; its result
        is returned) and answer it in the writer's thread: read it from the master end, handle it,
        and wait until the status packets it made are readable on the driver's end (``reader_fd``),
        each step at most ``timeout`` s. A driver that writes through this (``rig.dynamixel``'s
        ``answer``) starts its packet timeout with the answer already there, as a real servo's
        arrives within microseconds whatever the host's load; the thread alone, on a loaded
        machine, could be scheduled too late for it. A servo that does not answer (``no_reply``)
        still does not, and with a ``reply_delay`` the thread answers, late, as before."""
        if self.reply_delay:
            return write()
        with self._serving:
            self._handle_stale()
            n = write()
            sent, end = self.sent, time.monotonic() + timeout
            try:
                got = 0
                while got < n and time.monotonic() < end:  # the packet crossing the pseudo-terminal
                    got += self._read_ready(max(0.0, end - time.monotonic()))
                self._drain()
            except (OSError, ValueError):  # unplugged meanwhile: the driver finds out on its read
                return n
            want = self.sent - sent
        end = time.monotonic() + timeout
        while want and time.monotonic() < end:  # and the answer crossing back
            try:
                select.select([reader_fd], [], [], max(0.0, end - time.monotonic()))
                if struct.unpack("i", fcntl.ioctl(reader_fd, termios.FIONREAD, b"\0\0\0\0"))[0] >= want:
                    break
            except (OSError, ValueError):
                break
            time.sleep(0.0002)  # readable, but not all of it yet
        return n

    def _parse(self, buf: bytearray) -> int:
        """Handle one packet at the start of ``buf``; bytes consumed (0: need more)."""
        if len(buf) >= 1 and buf[0] != 0xFF:
            return 1
        if len(buf) < 4:
            return 0
        if buf[1] != 0xFF:
            return 1
        if buf[2] == 0xFD and buf[3] == 0x00:
            if len(buf) < 7:
                return 0
            length = buf[5] | (buf[6] << 8)
            total = 7 + length
            if length < 3 or length > 1024:
                return 1
            if len(buf) < total:
                return 0
            pkt = bytes(buf[:total])
            self.packets += 1
            ok = crc16(pkt[:-2]) == (pkt[-2] | (pkt[-1] << 8))
            body = _unstuff(pkt[7:-2])
            with self._lock:
                self._handle2(pkt[4], body[0], body[1:], ok)
            return total
        length = buf[3]
        total = 4 + length
        if length < 2:
            return 1
        if len(buf) < total:
            return 0
        pkt = bytes(buf[:total])
        self.packets += 1
        ok = (~sum(pkt[2:-1])) & 0xFF == pkt[-1]
        with self._lock:
            self._handle1(pkt[2], pkt[4], pkt[5:-1], ok)
        return total

    def _send(self, data: bytes) -> None:
        if self._mute:
            return
        if self.reply_delay:
            time.sleep(self.reply_delay)
        try:
            self.sent += os.write(self._master, data)
        except OSError:
            pass

    # -- Protocol 1.0
    def _status1(self, s: EmulatedServo, error: int, params: bytes = b"") -> None:
        error |= s.status_error  # read before the fault's countdown can clear it
        fault = self._take_fault(s.id)
        if fault and fault["kind"] == "no_reply":
            return
        body = bytes([s.id, len(params) + 2, error & 0x7F]) + params
        chk = (~sum(body)) & 0xFF
        if fault and fault["kind"] == "bad_checksum":
            chk ^= 0x5A
        self._send(b"\xff\xff" + body + bytes([chk]))

    def _handle1(self, id: int, inst: int, params: bytes, ok: bool) -> None:
        if id == BROADCAST:
            if ok and inst == SYNC_WRITE and len(params) >= 2:
                addr, n = params[0], params[1]
                for k in range(2, len(params) - n, n + 1):
                    s = self.servos.get(params[k])
                    if s is not None and s.protocol == 1.0:
                        s.write(addr, params[k + 1:k + 1 + n])
            return
        s = self.servos.get(id)
        if s is None or s.protocol != 1.0:
            return
        level = s.get("status_return_level")
        if not ok:
            self.bad_packets += 1
            self._status1(s, P1_CHECKSUM)
            return
        if inst == PING:
            self._status1(s, 0)
        elif inst == READ and len(params) == 2:
            if level >= 1:
                self._status1(s, 0, s.read(params[0], params[1]))
        elif inst == WRITE and len(params) >= 2:
            err = s.write(params[0], params[1:])
            if level >= 2:
                self._status1(s, err)
        else:
            self._status1(s, P1_INSTRUCTION)

    # -- Protocol 2.0
    def _status2(self, s: EmulatedServo, error: int, params: bytes = b"") -> None:
        if s.get("hardware_error_status"):  # read before the fault's countdown can clear it
            error |= P2_ALERT
        fault = self._take_fault(s.id)
        if fault and fault["kind"] == "no_reply":
            return
        body = _stuff(bytes([0x55, error]) + params)
        n = len(body) + 2
        head = bytes([0xFF, 0xFF, 0xFD, 0x00, s.id, n & 0xFF, n >> 8])
        crc = crc16(head + body)
        if fault and fault["kind"] == "bad_checksum":
            crc ^= 0x5A5A
        self._send(head + body + bytes([crc & 0xFF, crc >> 8]))

    def _handle2(self, id: int, inst: int, params: bytes, ok: bool) -> None:
        if id == BROADCAST:
            if not ok:
                return
            if inst == SYNC_WRITE and len(params) >= 4:
                addr, n = params[0] | (params[1] << 8), params[2] | (params[3] << 8)
                for k in range(4, len(params) - n, n + 1):
                    s = self.servos.get(params[k])
                    if s is not None and s.protocol == 2.0:
                        s.write(addr, params[k + 1:k + 1 + n])
            elif inst == SYNC_READ and len(params) >= 4:
                addr, n = params[0] | (params[1] << 8), params[2] | (params[3] << 8)
                for i in params[4:]:
                    s = self.servos.get(i)
                    if s is not None and s.protocol == 2.0:
                        self._status2(s, 0, s.read(addr, n))
            elif inst == PING:
                for s in sorted(self.servos.values(), key=lambda s: s.id):
                    if s.protocol == 2.0:
                        self._status2(s, 0, self._ping_params(s))
            return
        s = self.servos.get(id)
        if s is None or s.protocol != 2.0:
            return
        level = s.get("status_return_level")
        if not ok:
            self.bad_packets += 1
            self._status2(s, P2_CRC)
            return
        if inst == PING:
            self._status2(s, 0, self._ping_params(s))
        elif inst == READ and len(params) == 4:
            if level >= 1:
                self._status2(s, 0, s.read(params[0] | (params[1] << 8), params[2] | (params[3] << 8)))
        elif inst == WRITE and len(params) >= 3:
            err = s.write(params[0] | (params[1] << 8), params[2:])
            if level >= 2:
                self._status2(s, err)
        else:
            self._status2(s, P2_INSTRUCTION)

    @staticmethod
    def _ping_params(s: EmulatedServo) -> bytes:
        m = s.get("model_number")
        return bytes([m & 0xFF, m >> 8, s.get("firmware_version")])

    def __repr__(self) -> str:
        ids = {i: s.spec.name for i, s in sorted(self.servos.items())}
        return f"DynamixelEmulator(port={self.port!r}, servos={ids})"


def emulate_joints(joints: list, clock: Any = None, *, model: str = "xm430", seed: int = 0):
    """Put simulated joints behind one emulated Dynamixel bus, so the real driver and SDK drive them.

    Args:
        joints: ``rig.rigfile.JointConfig`` s with ``servo = "sim"`` (their hidden imperfections are kept).
        clock: a real-time ``rig.sim.SimClock`` (default: a new one).
        model: the emulated model. ``"xm430"`` (extended position: any joint range) by default; an
            ``"ax-12a"`` covers only ±512 ticks around ``zero_tick``.

    Returns ``(emulator, dynamixel_joints, physics)``: the running :class:`DynamixelEmulator` (close it),
    the joints rewritten as ``servo = "dynamixel"`` on ``emulator.port`` (same names, ids, ticks and
    limits) for ``DynamixelServo.from_configs``, and ``{name: SimServoPhysics}`` whose ``true_q()``
    feeds a simulated camera.
    """
    import dataclasses

    from rig.sim.clock import SimClock
    from rig.sim.servo import SimServo

    clock = clock if clock is not None else SimClock(realtime=True)
    spec = model_spec(model)
    emu = DynamixelEmulator()
    out, physics = [], {}
    try:
        for j in joints:
            sim = SimServo(j, clock, seed=seed)
            ph = SimServoPhysics(sim, j.rad_per_tick, j.zero_tick)
            emu.add(EmulatedServo(j.id, model, position=ph.position(time.monotonic()), physics=ph))
            physics[j.name] = ph
            out.append(dataclasses.replace(j, servo="dynamixel", port=emu.port, model=model,
                                           baudrate=1_000_000, sim={}))
        if spec.protocol == 1.0:
            for s in emu.servos.values():
                lo = s.get("cw_angle_limit")
                if not lo <= s.pos <= s.get("ccw_angle_limit"):
                    raise ValueError(f"servo {s.id}: start tick {s.pos:.0f} is outside the AX-12A's 0..1023; "
                                     "use model xm430")
    except BaseException:
        emu.close()
        raise
    return emu, out, physics


__all__ = ["emulate_joints", "DynamixelEmulator", "EmulatedServo", "SimServoPhysics", "ServoPhysics", "FAULT_KINDS", "crc16", "MODELS"]
