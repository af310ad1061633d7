"""Dynamixel servos over the real dynamixel-sdk: AX-12A (Protocol 1.0) and XL430/XM430 (Protocol 2.0).

Two classes:

- :class:`DynamixelBus` — one serial port, several servo ids. One lock around every transaction
  (the SDK is not thread-safe), retries with debug logging, one clear error per kind of failure,
  a handshake that pings every expected id, checks model numbers and lists everything missing,
  sync write of goals, torque off on close. The SDK's packet timeout is computed from the adapter's
  USB latency timer (read from sysfs where the adapter is an FTDI, else 16 ms, the SDK's constant;
  override with ``latency_timer_ms=`` or the environment variable ``I2J_DXL_LATENCY_MS``).
- :class:`DynamixelServo` — one joint (``rig.servo.Servo``) in joint radians:
  ``q = (ticks - zero_tick) * rad_per_tick``. AX-12A in joint mode (ticks 0..1023 over 300°) or
  wheel mode (velocity; no multi-turn position); X-series in extended-position mode (multi-turn,
  ±256 turns) or wheel (velocity) mode.

Errors (all :class:`rig.errors.ServoError`, exit status 1 unless said): :class:`PortNotFoundError`,
:class:`PortPermissionError`, :class:`PortOpenError`, :class:`ServoSilentError` (no status packet),
:class:`ServoCorruptError` (garbled status packet), :class:`ServoModelError` (wrong model number),
:class:`ServoMissingError` (handshake: every missing id and wrong model at once),
:class:`ServoStatusError` (error bits in the status packet), :class:`ServoRangeError` (a goal the
servo cannot reach in its mode; exit status 2), :class:`rig.errors.PortLostError` (the adapter went
away in use: the OS's ``termios.error`` / ``SerialException`` never leaves this module; the SDK's
port state is reset and the port closed, so nothing waits on it). Each names the port, the id, the register and the
SDK's own text, and says what to do next.
"""

from __future__ import annotations

import glob
import logging
import math
import os
import select
import termios
import threading
from typing import Callable, Iterable

import dynamixel_sdk as sdk
import serial

from rig.dynamixel_tables import (
    P1_ERROR_BITS, P2_ALERT, X_HARDWARE_ERROR_BITS, X_TABLE, X_MODE_EXTENDED_POSITION, X_MODE_VELOCITY, ModelSpec,
    decode, encode, model_name, model_spec,
)
from rig.errors import PortLostError, RigFileError, ServoError
from rig.servo import Servo

log = logging.getLogger(__name__)

SDK_LATENCY_TIMER_MS = 16  # dynamixel_sdk.port_handler.LATENCY_TIMER, the SDK's assumption


class PortNotFoundError(ServoError):
    """The serial port does not exist (adapter unplugged, wrong path)."""


class PortPermissionError(ServoError):
    """The serial port exists but this user may not open it."""


class PortOpenError(ServoError):
    """The serial port exists but cannot be opened as a serial port (busy, not a tty, baud rate)."""


class ServoSilentError(ServoError):
    """A servo id sends no status packet."""


class ServoCorruptError(ServoError):
    """A servo's status packet arrives garbled (checksum/CRC, length), retries exhausted."""


class ServoModelError(ServoError):
    """A servo answers with another model number than the rig file says."""


class ServoMissingError(ServoError):
    """The handshake found servos missing or of the wrong model; ``missing`` and ``wrong`` list them."""

    def __init__(self, message: str, missing: list[int], wrong: dict[int, int], found: dict[int, int]):
        super().__init__(message)
        self.missing, self.wrong, self.found = missing, wrong, found


class ServoStatusError(ServoError):
    """A servo reports error bits (overheating, overload, voltage, angle limit, access...)."""

    def __init__(self, message: str, bits: int):
        super().__init__(message)
        self.bits = bits


class ServoRangeError(ServoError):
    """A goal outside what the servo can reach in its mode (bad input: exit status 2)."""

    exit_code = 2


def adapter_latency_ms(port: str) -> int | None:
    """The USB-serial adapter's latency timer, ms, where the kernel exposes it (FTDI: U2D2, USB2Dynamixel)."""
    name = os.path.basename(os.path.realpath(port))
    try:
        with open(f"/sys/bus/usb-serial/devices/{name}/latency_timer") as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return None


def serial_ports() -> list[str]:
    """Serial adapters present on this machine (for error messages)."""
    found = sorted(set(glob.glob("/dev/ttyUSB*") + glob.glob("/dev/ttyACM*") + glob.glob("/dev/serial/by-id/*")))
    try:
        from serial.tools import list_ports

        found += [p.device for p in list_ports.comports() if p.device not in found]
    except Exception:  # listing ports is a courtesy in an error message; never fail on it
        pass
    return found


class _PortHandler(sdk.PortHandler):
    """The SDK's port with two fixes: a per-port latency timer, and a read that waits in ``select``.

    The SDK computes every packet timeout from its module constant ``LATENCY_TIMER`` (16 ms) and then
    polls a non-blocking read in a loop: a whole core busy, and under the GIL the thread that should
    answer (an emulator, a camera grabber) starves. Waiting in ``select`` for at most the time left
    keeps the SDK's own timeout logic and frees the core.

    ``answer``: for a device emulated in this process (``rig.sim.dynamixel_emulator``), its
    ``answer(write, fd)``: each packet is written through it, and it answers in this thread before
    the SDK starts the packet timeout, so a loaded machine cannot starve the answer past it.
    """

    def __init__(self, port_name: str, latency_timer_ms: float, answer: Callable | None = None):
        super().__init__(port_name)
        self.latency_timer_ms = float(latency_timer_ms)
        self.answer = answer

    def writePort(self, packet):  # noqa: N802 (SDK name)
        if self.answer is None:
            return super().writePort(packet)
        return self.answer(lambda: super(_PortHandler, self).writePort(packet), self.ser.fileno())

    def setPacketTimeout(self, packet_length):  # noqa: N802 (SDK name)
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = (self.tx_time_per_byte * packet_length) + (self.latency_timer_ms * 2.0) + 2.0

    def readPort(self, length):  # noqa: N802 (SDK name)
        data = self.ser.read(length)
        if data or os.name != "posix":
            return data
        left_ms = self.packet_timeout - self.getTimeSinceStart()
        if left_ms > 0:
            try:
                select.select([self.ser.fileno()], [], [], min(left_ms, 5.0) / 1000.0)
            except (OSError, ValueError):
                return data
            data = self.ser.read(length)
        return data


_BUSES: dict[str, "DynamixelBus"] = {}
_BUSES_LOCK = threading.Lock()


class DynamixelBus:
    """One serial port with one or more Dynamixel servos of one protocol.

    Args:
        port: device path (``/dev/ttyUSB0``, ``/dev/serial/by-id/...``, a pseudo-terminal).
        baudrate: bits/s; one the SDK can set (57600, 115200, 1000000, ...).
        protocol: 1.0 (AX-12A) or 2.0 (X-series).
        latency_timer_ms: the adapter's USB latency timer, ms; None: ``I2J_DXL_LATENCY_MS``, else the
            adapter's sysfs value, else the SDK's 16.
        retries: tries per transaction before an error is raised.
        answer: a device emulated in this process answers through it (see ``_PortHandler``).

    Registers are named (``rig.dynamixel_tables``); the model of each id is known from
    :meth:`attach` or :meth:`handshake`.
    """

    def __init__(self, port: str, baudrate: int = 1_000_000, protocol: float = 1.0, *,
                 latency_timer_ms: float | None = None, retries: int = 3, answer: Callable | None = None):
        if protocol not in (1.0, 2.0):
            raise RigFileError(f"Dynamixel protocol {protocol!r}; it is 1.0 (AX-12A) or 2.0 (X-series)")
        if latency_timer_ms is None:
            env = os.environ.get("I2J_DXL_LATENCY_MS")
            if env:
                try:
                    latency_timer_ms = float(env)
                except ValueError:
                    raise RigFileError(f"I2J_DXL_LATENCY_MS={env!r} must be a number of milliseconds") from None
            else:
                latency_timer_ms = adapter_latency_ms(port) or SDK_LATENCY_TIMER_MS
        self.port, self.baudrate, self.protocol = port, int(baudrate), float(protocol)
        self.latency_timer_ms = float(latency_timer_ms)
        self.retries = max(1, int(retries))
        self.models: dict[int, str] = {}
        self._lock = threading.RLock()
        self._ph = _PortHandler(port, self.latency_timer_ms, answer)
        self._pk = sdk.PacketHandler(self.protocol)
        self._refs = 0
        self._key: str | None = None
        self.is_open = False

    # -- opening
    @classmethod
    def shared(cls, port: str, baudrate: int = 1_000_000, protocol: float = 1.0, **kw) -> "DynamixelBus":
        """The open bus on ``port`` (one per port in this process), opening it on first use.

        Every caller must :meth:`release` it once; the port closes at the last release.
        """
        key = os.path.realpath(port)
        with _BUSES_LOCK:
            bus = _BUSES.get(key)
            if bus is not None and bus.is_open:
                if bus.baudrate != int(baudrate) or bus.protocol != float(protocol):
                    raise RigFileError(
                        f"port {port} is already open at {bus.baudrate} baud, Protocol {bus.protocol}; a joint asks "
                        f"for {baudrate} baud, Protocol {protocol}. Servos on one port share baud rate and protocol")
            else:
                bus = cls(port, baudrate, protocol, **kw)
                bus.open()
                bus._key = key
                _BUSES[key] = bus
            bus._refs += 1
            return bus

    def acquire(self) -> "DynamixelBus":
        """One more reference to a bus from :meth:`shared` (give it back with :meth:`release`)."""
        with _BUSES_LOCK:
            self._refs += 1
        return self

    def release(self) -> None:
        """Give back a reference from :meth:`shared`; the last one closes the port."""
        with _BUSES_LOCK:
            self._refs -= 1
            if self._refs > 0:
                return
            if self._key is not None and _BUSES.get(self._key) is self:
                del _BUSES[self._key]
        self.close()

    def open(self) -> "DynamixelBus":
        if self.is_open:
            return self
        if self._ph.getCFlagBaud(self.baudrate) <= 0:
            raise RigFileError(f"baudrate {self.baudrate} for {self.port} is not one the Dynamixel SDK can set; use one "
                               "of 9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000 (and set the servos to it)")
        if not os.path.exists(self.port):
            ports = serial_ports()
            raise PortNotFoundError(
                f"serial port {self.port} does not exist: is the Dynamixel adapter (U2D2, USB2Dynamixel) plugged in "
                f"and powered? Serial ports on this machine: {ports or 'none'}. Fix port = in the rig file")
        try:
            self._ph.setBaudRate(self.baudrate)  # opens the port
        except (serial.SerialException, OSError) as e:
            errno = getattr(e, "errno", None)
            text = str(e)
            if errno == 13 or "Permission denied" in text or "Errno 13" in text:
                raise PortPermissionError(
                    f"no permission to open serial port {self.port} ({text}). Add your user to the group that owns "
                    f"it (Linux: sudo usermod -aG dialout $USER, then log out and in again)") from None
            if errno == 2 or "No such file" in text:
                raise PortNotFoundError(f"serial port {self.port} vanished while opening ({text}); plug the adapter "
                                        "back in") from None
            raise PortOpenError(f"cannot open serial port {self.port} at {self.baudrate} baud ({text}). Is another "
                                "program (Dynamixel Wizard, another i2j) holding it? Is it a serial device?") from None
        self.is_open = True
        log.debug("opened %s at %d baud, Protocol %.1f, latency timer %.1f ms", self.port, self.baudrate,
                  self.protocol, self.latency_timer_ms)
        return self

    # -- the one transaction primitive
    def _where(self, id: int, what: str) -> str:
        return f"servo id {id} on {self.port} ({what})"

    def _check_open(self, where: str) -> None:
        if not self.is_open:
            if not os.path.exists(self.port):
                raise PortLostError(f"{where}: the serial adapter on {self.port} is gone")
            raise PortOpenError(f"{where}: the port is closed")

    def _port_lost(self, where: str, e: BaseException) -> PortLostError:
        """The adapter is gone: reset the SDK's port state, close the port, name the error."""
        self._ph.is_using = False
        try:
            self._ph.closePort()
        except Exception:  # closing a port whose device vanished may fail too; it is closed for us
            pass
        self.is_open = False
        return PortLostError(f"{where}: the serial adapter on {self.port} is gone ({type(e).__name__}: {e}); every "
                             "servo on it is out of reach and may still hold its goal. Plug the adapter back in and "
                             "check the servos' power")

    def _call(self, where: str, fn):
        """``fn()`` (one SDK call) with the OS's errors of a lost port turned into PortLostError, and
        the SDK's port state reset whatever stops the call (a signal, KeyboardInterrupt)."""
        try:
            return fn()
        except (OSError, serial.SerialException, termios.error) as e:
            raise self._port_lost(where, e) from None
        except BaseException:
            self._ph.is_using = False  # the next transaction must not find the port "busy"
            raise

    def _transact(self, id: int, what: str, fn):
        """Run ``fn() -> (value, comm_result, error)`` under the lock, with retries; value or raise."""
        where = self._where(id, what)
        self._check_open(where)
        last = (None, sdk.COMM_TX_FAIL, 0)
        with self._lock:
            for attempt in range(1, self.retries + 1):
                value, comm, error = self._call(where, fn)
                last = (value, comm, error)
                if comm == sdk.COMM_SUCCESS and error == 0:
                    return value
                if comm == sdk.COMM_SUCCESS:
                    # Protocol 1.0 checksum bit / Protocol 2.0 CRC error: our packet was hit by noise; try again.
                    retry = (self.protocol == 1.0 and error == 16) or (self.protocol == 2.0 and (error & 0x7F) == 3)
                    if not retry:
                        raise self._status_error(id, what, error)
                    log.debug("%s: try %d/%d: %s", self._where(id, what), attempt, self.retries,
                              self._pk.getRxPacketError(error))
                else:
                    log.debug("%s: try %d/%d: %s", self._where(id, what), attempt, self.retries,
                              self._pk.getTxRxResult(comm))
            _, comm, error = last
            if comm == sdk.COMM_SUCCESS:
                raise self._status_error(id, what, error)
            text = self._pk.getTxRxResult(comm)
            if comm == sdk.COMM_RX_TIMEOUT:
                raise ServoSilentError(
                    f"{self._where(id, what)} does not answer after {self.retries} tries: {text} Check that it is "
                    f"powered (AX-12A 9-12 V, X-series 12 V), cabled, and set to id {id} at {self.baudrate} baud "
                    f"and Protocol {self.protocol} (Dynamixel Wizard can scan for it)")
            if comm == sdk.COMM_RX_CORRUPT:
                raise ServoCorruptError(
                    f"{self._where(id, what)}: garbled status packets after {self.retries} tries: {text} Check "
                    f"cables and connectors, that every servo on the bus runs at {self.baudrate} baud, and that no "
                    f"two servos share id {id}")
            raise ServoCorruptError(f"{self._where(id, what)}: transaction failed after {self.retries} tries: {text}")

    def _status_error(self, id: int, what: str, error: int) -> ServoStatusError:
        text = self._pk.getRxPacketError(error)
        if self.protocol == 1.0:
            names = [n for b, n in P1_ERROR_BITS.items() if error & b]
            advice = {"angle limit": "the goal lies outside the servo's CW/CCW angle limits",
                      "overheating": "let it cool and reduce the load",
                      "overload": "reduce the load; the servo turned its torque off",
                      "input voltage": "check the supply (AX-12A: 9-12 V)"}
            hint = "; ".join(advice[n] for n in names if n in advice) or "see the AX-12A manual"
            return ServoStatusError(f"{self._where(id, what)} reports error bits 0x{error:02x} "
                                    f"({', '.join(names)}): {text} {hint}", error)
        detail = ""
        if error & P2_ALERT:
            hw, comm, _ = self._pk.read1ByteTxRx(self._ph, id, X_TABLE["hardware_error_status"].address)
            if comm == sdk.COMM_SUCCESS:
                names = [n for b, n in X_HARDWARE_ERROR_BITS.items() if hw & b] or ["none left by the time it was read"]
                detail = (f" hardware_error_status 0x{hw:02x} ({', '.join(names)}): the servo turned its torque "
                          f"off; fix the cause, then reboot it (power cycle)")
        if (error & 0x7F) == 7 and what.startswith("write"):
            detail += (" (EEPROM registers, such as operating_mode or the position limits, can be written with "
                       "torque off only; read-only registers never)")
        return ServoStatusError(f"{self._where(id, what)} reports error 0x{error:02x}: {text}{detail}", error)

    # -- registers by name
    def _spec(self, id: int) -> ModelSpec:
        try:
            return model_spec(self.models[id])
        except KeyError:
            raise ServoError(f"servo id {id} on {self.port} is not attached to the bus; call attach(id, model) or "
                             "handshake first") from None

    def attach(self, id: int, model: str) -> None:
        spec = model_spec(model)
        if spec.protocol != self.protocol:
            raise RigFileError(f"servo id {id} ({model}) speaks Protocol {spec.protocol}, but the bus on {self.port} "
                               f"runs Protocol {self.protocol}; put it on its own port")
        self.models[id] = model

    def ping(self, id: int) -> int:
        """The model number servo ``id`` answers with."""
        return self._transact(id, "ping", lambda: self._pk.ping(self._ph, id))

    def read(self, id: int, register: str) -> int:
        """One register's value (signed where the register is)."""
        reg = self._spec(id).register(register)
        data = self._transact(id, f"read {register}", lambda: self._pk.readTxRx(self._ph, id, reg.address, reg.size))
        return decode(reg, int.from_bytes(bytes(data[:reg.size]), "little"))

    def read_block(self, id: int, first: str, length: int) -> bytes:
        """``length`` raw bytes from register ``first`` on (one transaction)."""
        reg = self._spec(id).register(first)
        data = self._transact(id, f"read {length} bytes from {first}",
                              lambda: self._pk.readTxRx(self._ph, id, reg.address, length))
        return bytes(data[:length])

    def write(self, id: int, register: str, value: int) -> None:
        """Write one register and wait for the servo's acknowledgement."""
        reg = self._spec(id).register(register)
        if reg.area == "ro":
            raise ServoError(f"{self._where(id, 'write ' + register)}: {register} is read-only")
        raw = list(encode(reg, int(value)).to_bytes(reg.size, "little"))
        self._transact(id, f"write {register}={value}",
                       lambda: (None, *self._pk.writeTxRx(self._ph, id, reg.address, reg.size, raw)))

    def read_many(self, register: str, ids: Iterable[int]) -> dict[int, int]:
        """One register of several servos: a sync read on Protocol 2.0, one read each on Protocol 1.0."""
        ids = list(ids)
        if self.protocol == 2.0 and len(ids) > 1:
            self._check_open(f"sync read of {register} from ids {ids} on {self.port}")
            reg = self._spec(ids[0]).register(register)
            with self._lock:
                group = sdk.GroupSyncRead(self._ph, self._pk, reg.address, reg.size)
                for i in ids:
                    group.addParam(i)
                for attempt in range(1, self.retries + 1):
                    comm = self._call(f"sync read of {register} from ids {ids} on {self.port}", group.txRxPacket)
                    if comm == sdk.COMM_SUCCESS and all(group.isAvailable(i, reg.address, reg.size) for i in ids):
                        return {i: decode(reg, group.getData(i, reg.address, reg.size)) for i in ids}
                    log.debug("sync read %s of %s on %s: try %d/%d: %s", register, ids, self.port, attempt,
                              self.retries, self._pk.getTxRxResult(comm))
            # Find out which one fails, and say so, by reading them one by one.
        return {i: self.read(i, register) for i in ids}

    def sync_write(self, register: str, values: dict[int, int]) -> None:
        """Write one register of several servos in one broadcast packet (no acknowledgement)."""
        if not values:
            return
        ids = list(values)
        self._check_open(f"sync write of {register} to ids {ids} on {self.port}")
        reg = self._spec(ids[0]).register(register)
        with self._lock:
            group = sdk.GroupSyncWrite(self._ph, self._pk, reg.address, reg.size)
            for i, v in values.items():
                if self._spec(i).register(register) != reg:
                    raise ServoError(f"sync write of {register} on {self.port}: servo {i} has it elsewhere")
                group.addParam(i, list(encode(reg, int(v)).to_bytes(reg.size, "little")))
            last = sdk.COMM_TX_FAIL
            for attempt in range(1, self.retries + 1):
                last = self._call(f"sync write of {register} to ids {ids} on {self.port}", group.txPacket)
                if last == sdk.COMM_SUCCESS:
                    return
                log.debug("sync write %s to %s on %s: try %d/%d: %s", register, ids, self.port, attempt,
                          self.retries, self._pk.getTxRxResult(last))
        raise ServoCorruptError(f"sync write of {register} to ids {ids} on {self.port} failed after {self.retries} "
                                f"tries: {self._pk.getTxRxResult(last)} Is the adapter still connected?")

    # -- handshake
    def handshake(self, expected: dict[int, str]) -> dict[int, int]:
        """Ping every expected id (``{id: model}``), check its model number, attach it.

        Returns ``{id: model_number}``. Raises :class:`ServoMissingError` listing every missing id and
        every wrong model at once (not just the first), or :class:`ServoModelError` for a single wrong one.
        """
        found: dict[int, int] = {}
        missing: list[int] = []
        wrong: dict[int, int] = {}
        errors: dict[int, str] = {}
        for id, model in expected.items():
            spec = model_spec(model)
            if spec.protocol != self.protocol:
                raise RigFileError(f"servo id {id} ({model}) speaks Protocol {spec.protocol}; the bus on {self.port} "
                                   f"runs Protocol {self.protocol}")
            try:
                number = self.ping(id)
            except ServoError as e:
                missing.append(id)
                errors[id] = str(e)
                continue
            found[id] = number
            if number not in spec.model_numbers:
                wrong[id] = number
            else:
                self.models[id] = model
        if not missing and not wrong:
            return found
        parts = []
        if missing:
            first = errors[missing[0]]
            parts.append(f"missing id(s) {missing} (no answer to ping; first: {first})")
        for id, number in wrong.items():
            spec = model_spec(expected[id])
            parts.append(f"id {id} is model number {number} ({model_name(number) or 'a model i2j does not drive'}), "
                         f"the rig file says {spec.name} (model number {'/'.join(map(str, spec.model_numbers))})")
        ok = {i: model_name(n) for i, n in found.items() if i not in wrong}
        msg = (f"Dynamixel handshake on {self.port} ({self.baudrate} baud, Protocol {self.protocol}): "
               + "; ".join(parts) + f". Answered correctly: {ok or 'none'}. Check power, cables, ids and baud "
               "rates, or fix id/model in the rig file")
        if len(wrong) == 1 and not missing:
            raise ServoModelError(msg)
        raise ServoMissingError(msg, missing, wrong, found)

    # -- closing
    def torque_off_all(self, tries: int = 3) -> list[int]:
        """Torque off every attached servo, each with ``tries`` tries; returns the ids that refused."""
        failed = []
        for id in list(self.models):
            for attempt in range(1, tries + 1):
                try:
                    self.write(id, "torque_enable", 0)
                    break
                except ServoError as e:
                    log.debug("torque off id %d on %s, try %d/%d: %s", id, self.port, attempt, tries, e)
            else:
                failed.append(id)
        return failed

    def close(self) -> None:
        """Torque off every attached servo (with retries), then close the port."""
        if not self.is_open:
            return
        try:
            failed = self.torque_off_all()
            if failed:
                log.warning("could not turn torque off on ids %s on %s: they may still hold", failed, self.port)
        finally:
            with self._lock:
                try:
                    self._ph.closePort()
                finally:
                    self.is_open = False

    def __enter__(self) -> "DynamixelBus":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"DynamixelBus({self.port!r}, {self.baudrate}, protocol={self.protocol}, ids={sorted(self.models)})"


class DynamixelServo(Servo):
    """One joint driven by one Dynamixel servo, in joint radians.

    Args:
        bus: the open :class:`DynamixelBus` (shared by the joints on one port).
        id: servo id on that bus.
        model: ``"ax-12a"`` | ``"xl430"`` | ``"xm430"``.
        name: the joint's name.
        rad_per_tick: joint rad per servo tick (gear and spool included; the sign gives the direction).
        zero_tick: servo tick at q = 0.
        mode: ``"joint"`` (AX-12A default: position 0..1023 over 300°), ``"extended"`` (X-series
            default: multi-turn position), ``"wheel"`` (velocity only: :meth:`command_velocity`;
            :meth:`read` gives None as there is no multi-turn position).
        handshake: ping the id and check the model number now.

    The mode is written at construction (EEPROM: torque is turned off first). Torque comes on with the
    first goal; :meth:`close` turns it off (with retries, in ``finally``) and releases the bus.
    """

    def __init__(self, bus: DynamixelBus, id: int, model: str = "ax-12a", *, name: str = "q",
                 rad_per_tick: float | None = None, zero_tick: float | None = None, mode: str | None = None,
                 handshake: bool = True, owns_bus: bool = False):
        self.bus, self.id, self.name = bus, int(id), name
        self.spec = model_spec(model)
        self.rad_per_tick = float(rad_per_tick if rad_per_tick is not None else self.spec.rad_per_tick)
        if self.rad_per_tick == 0:
            raise RigFileError(f"joint {name!r}: rad_per_tick must not be 0")
        self.zero_tick = float(zero_tick if zero_tick is not None else
                               (512 if self.spec.protocol == 1.0 else 2048))
        default_mode = "joint" if self.spec.protocol == 1.0 else "extended"
        self.mode = mode or default_mode
        allowed = ("joint", "wheel") if self.spec.protocol == 1.0 else ("extended", "wheel")
        if self.mode not in allowed:
            raise RigFileError(f"joint {name!r}: mode {self.mode!r} for {self.spec.name}; choose one of {allowed}")
        self._owns_bus = owns_bus
        self._closed = False
        self._torque: bool | None = None
        self._velocity_limit: int | None = None   # X-series wheel mode, velocity units
        if handshake:
            bus.handshake({self.id: self.spec.name})
        else:
            bus.attach(self.id, self.spec.name)
        self._configure()

    # -- construction from the rig file
    @classmethod
    def from_config(cls, joint_cfg, **kw) -> "DynamixelServo":
        """A servo for one ``rig.rigfile.JointConfig`` (``servo = "dynamixel"``); shares the port's bus."""
        return cls.from_configs([joint_cfg], **kw)[0]

    @classmethod
    def from_configs(cls, joint_cfgs, *, latency_timer_ms: float | None = None, retries: int = 3,
                     modes: dict[str, str] | None = None,
                     answerers: dict[str, Callable] | None = None) -> list["DynamixelServo"]:
        """Servos for several joints, in order; joints on one port share one bus and one handshake.

        The handshake of each port pings every id first and raises one error listing all that are
        missing. ``modes`` maps joint names to a mode (default: joint / extended). ``answerers``:
        ``{port: answer}`` of the devices emulated in this process (``rig.sim.hil``), which answer
        in the bus's thread (``_PortHandler``).
        """
        cfgs = list(joint_cfgs)
        for c in cfgs:
            if c.servo != "dynamixel":
                raise RigFileError(f"joint {c.name!r} has servo = {c.servo!r}; DynamixelServo needs servo = \"dynamixel\"")
        by_port: dict[str, list] = {}
        for c in cfgs:
            by_port.setdefault(c.port, []).append(c)
        servos: dict[str, DynamixelServo] = {}
        buses: list[DynamixelBus] = []
        try:
            for port, group in by_port.items():
                protos = {model_spec(c.model).protocol for c in group}
                bauds = {c.baudrate for c in group}
                if len(protos) > 1 or len(bauds) > 1:
                    raise RigFileError(f"joints {[c.name for c in group]} share port {port} but mix protocols "
                                       f"{sorted(protos)} or baud rates {sorted(bauds)}; one port, one of each")
                ids = [c.id for c in group]
                if len(set(ids)) != len(ids):
                    raise RigFileError(f"joints {[c.name for c in group]} on port {port} repeat a servo id: {ids}")
                bus = DynamixelBus.shared(port, group[0].baudrate, protos.pop(), latency_timer_ms=latency_timer_ms,
                                          retries=retries, answer=(answerers or {}).get(port))
                buses.append(bus)
                bus.handshake({c.id: c.model for c in group})
                for c in group:
                    s = cls(bus, c.id, c.model, name=c.name, rad_per_tick=c.rad_per_tick, zero_tick=c.zero_tick,
                            mode=(modes or {}).get(c.name), handshake=False)
                    bus.acquire()  # each servo holds a reference; the one from shared() is released below
                    s._owns_bus = True
                    servos[c.name] = s
        except BaseException:
            for s in servos.values():
                s.close()
            raise
        finally:
            for bus in buses:
                bus.release()
        return [servos[c.name] for c in cfgs]

    # -- setup
    def _configure(self) -> None:
        b, i = self.bus, self.id
        if self.spec.protocol == 1.0:
            cw, ccw = (0, 0) if self.mode == "wheel" else (0, 1023)
            if (b.read(i, "cw_angle_limit"), b.read(i, "ccw_angle_limit")) != (cw, ccw):
                b.write(i, "torque_enable", 0)
                b.write(i, "cw_angle_limit", cw)
                b.write(i, "ccw_angle_limit", ccw)
            self.tick_range = (cw, ccw) if self.mode == "joint" else None
        else:
            want = X_MODE_VELOCITY if self.mode == "wheel" else X_MODE_EXTENDED_POSITION
            if b.read(i, "operating_mode") != want:
                b.write(i, "torque_enable", 0)  # EEPROM: writable with torque off only
                b.write(i, "operating_mode", want)
            self.tick_range = self.spec.tick_range if self.mode == "extended" else None
        self._torque = bool(b.read(i, "torque_enable"))

    # -- conversion
    def to_ticks(self, q: float) -> int:
        """Joint rad → servo ticks (rounded)."""
        return int(round(self.zero_tick + q / self.rad_per_tick))

    def to_rad(self, ticks: float) -> float:
        """Servo ticks → joint rad."""
        return (ticks - self.zero_tick) * self.rad_per_tick

    @property
    def q_range(self) -> tuple[float, float] | None:
        """The joint range (rad) the servo can reach in its mode, or None in wheel mode."""
        if self.tick_range is None:
            return None
        a, b = self.to_rad(self.tick_range[0]), self.to_rad(self.tick_range[1])
        return (min(a, b), max(a, b))

    # -- the Servo interface
    def goal_ticks(self, q: float) -> int:
        """The goal in ticks for joint value ``q`` (rad); ServoRangeError if the servo cannot reach it."""
        if self.mode == "wheel":
            raise ServoRangeError(f"joint {self.name!r} (id {self.id} on {self.bus.port}) is in wheel mode: "
                                  "use command_velocity, or mode joint/extended for positions")
        if not math.isfinite(q):
            raise ServoRangeError(f"joint {self.name!r}: goal {q!r} rad is not a number")
        t = self.to_ticks(q)
        lo, hi = self.tick_range
        if not lo <= t <= hi:
            lo_q, hi_q = self.q_range
            hint = (" An AX-12A in joint mode covers 300°; for more use an X-series servo in extended-position "
                    "mode, or change rad_per_tick/zero_tick.") if self.spec.protocol == 1.0 else ""
            raise ServoRangeError(f"joint {self.name!r}: goal {q:.4f} rad is tick {t}, outside {self.spec.name} "
                                  f"id {self.id}'s range {lo}..{hi} ({lo_q:.4f}..{hi_q:.4f} rad).{hint}")
        return t

    def command(self, q: float) -> None:
        """Send a position goal, joint rad (torque on with it)."""
        t = self.goal_ticks(q)
        if not self._torque:
            self.torque(True)
        self.bus.write(self.id, "goal_position", t)

    @staticmethod
    def command_many(servos: list["DynamixelServo"], qs: list[float]) -> None:
        """Goals for several joints at once: one sync write per bus (no acknowledgement)."""
        by_bus: dict[int, tuple[DynamixelBus, dict[int, int]]] = {}
        for s, q in zip(servos, qs, strict=True):
            t = s.goal_ticks(q)
            if not s._torque:
                s.torque(True)
            by_bus.setdefault(id(s.bus), (s.bus, {}))[1][s.id] = t
        for bus, goals in by_bus.values():
            bus.sync_write("goal_position", goals)

    def command_velocity(self, q_dot: float) -> None:
        """Wheel mode: a joint velocity, rad/s (clipped to the register's range)."""
        if self.mode != "wheel":
            raise ServoRangeError(f"joint {self.name!r} is in {self.mode} mode; command_velocity needs mode wheel")
        servo_rad_s = q_dot / self.rad_per_tick * self.spec.rad_per_tick
        units = int(round(servo_rad_s / self.spec.speed_unit))
        if not self._torque:
            self.torque(True)
        if self.spec.protocol == 1.0:
            mag = min(1023, abs(units))
            self.bus.write(self.id, "moving_speed", mag | (0x400 if units < 0 else 0))
        else:
            if self._velocity_limit is None:
                # EEPROM, locked while torque is on: read once, not one more transaction per command.
                self._velocity_limit = self.bus.read(self.id, "velocity_limit")
            limit = self._velocity_limit
            self.bus.write(self.id, "goal_velocity", max(-limit, min(limit, units)))

    def read_ticks(self) -> int:
        return self.bus.read(self.id, "present_position")

    def read(self) -> float | None:
        """Present position, joint rad (None in wheel mode: no multi-turn position there)."""
        if self.mode == "wheel":
            return None
        return self.to_rad(self.read_ticks())

    def read_state(self) -> dict[str, float | None]:
        """Position (rad), velocity (rad/s) and load (fraction of max, signed) in one transaction."""
        if self.spec.protocol == 1.0:
            raw = self.bus.read_block(self.id, "present_position", 6)  # 36: position, speed, load
            pos, spd, load = (int.from_bytes(raw[k:k + 2], "little") for k in (0, 2, 4))
            spd_units = (spd & 0x3FF) * (-1 if spd & 0x400 else 1)
            load_frac = (load & 0x3FF) / 1023 * (-1 if load & 0x400 else 1)
        else:
            raw = self.bus.read_block(self.id, "present_load", 10)  # 126: load, velocity, position
            load_frac = int.from_bytes(raw[0:2], "little", signed=True) / 1000
            spd_units = int.from_bytes(raw[2:6], "little", signed=True)
            pos = int.from_bytes(raw[6:10], "little", signed=True)
        q_dot = spd_units * self.spec.speed_unit / self.spec.rad_per_tick * self.rad_per_tick
        return {"q": None if self.mode == "wheel" else self.to_rad(pos), "q_dot": q_dot, "load": load_frac}

    def model_number(self) -> int:
        return self.bus.ping(self.id)

    def torque(self, on: bool) -> None:
        """Torque on or off. A servo in alarm (error bits in its status) still executes a torque-off
        and says so with the same bits: that torque-off is done, not refused."""
        try:
            self.bus.write(self.id, "torque_enable", 1 if on else 0)
        except ServoStatusError as e:
            if on:
                raise
            log.debug("joint %s: torque off acknowledged with error bits 0x%02x", self.name, e.bits)
        self._torque = bool(on)

    def close(self, torque_off: bool = True) -> None:
        """Torque off (three tries; ``torque_off=False`` leaves it holding), then release the bus.

        Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.bus.is_open and torque_off:
                for attempt in range(1, 4):
                    try:
                        self.torque(False)
                        break
                    except ServoError as e:
                        log.debug("joint %s: torque off, try %d/3: %s", self.name, attempt, e)
                else:
                    log.warning("joint %s (id %d on %s): could not turn torque off", self.name, self.id, self.bus.port)
        finally:
            self.bus.models.pop(self.id, None)
            if self._owns_bus:
                self.bus.release()

    def __repr__(self) -> str:
        return (f"DynamixelServo({self.name!r}, id={self.id}, {self.spec.name}, mode={self.mode}, "
                f"port={self.bus.port!r})")
