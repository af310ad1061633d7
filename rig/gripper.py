"""The supportive arm's pneumatic gripper, behind an Arduino on a serial line (pyserial).

Line protocol (ASCII, ``\\n``-terminated; the sketch is in docs/hardware.md):

=============  ==========================  ================================================
host sends     Arduino answers             meaning
=============  ==========================  ================================================
``G1``         ``OK G1``                   valve open: the gripper closes on the arm
``G0``         ``OK G0``                   valve shut: the gripper lets go
``?``          ``STATE 1`` / ``STATE 0``   the valve's state
(anything)     ``ERR <text>``              the Arduino refused (unknown command, fault)
=============  ==========================  ================================================

Opening the port resets most Arduinos (DTR); the driver asks ``?`` until the board answers
(``boot_timeout``). Every command waits for its acknowledgement; none within ``timeout`` s after
``retries`` tries is a :class:`GripperError` naming the port and what to check.
"""

from __future__ import annotations

import logging
import os
import threading
import time

import serial

from rig.errors import HardwareError

log = logging.getLogger(__name__)

try:  # pyserial's POSIX port lets termios.error (not an OSError) through from reset_input_buffer
    import termios

    _PORT_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError, termios.error)
except ImportError:  # Windows
    _PORT_ERRORS = (serial.SerialException, OSError)


class GripperError(HardwareError):
    """The gripper's Arduino is missing, silent, or refused a command."""


class Gripper:
    """On/off pneumatic gripper.

    Args:
        port: the Arduino's serial device (``/dev/ttyACM0``).
        baudrate: bits/s (the sketch's ``Serial.begin``).
        timeout: s to wait for each acknowledgement.
        retries: tries per command.
        boot_timeout: s to wait for the board to answer after opening the port (it resets on open).
        release_on_close: send ``G0`` on :meth:`close` (default False: the arm stays held; a dropped
            operative arm is the worse failure).
    """

    def __init__(self, port: str, baudrate: int = 115200, *, timeout: float = 0.5, retries: int = 2,
                 boot_timeout: float = 3.0, release_on_close: bool = False):
        self.port, self.baudrate = port, int(baudrate)
        self.timeout, self.retries = float(timeout), max(1, int(retries))
        self.release_on_close = release_on_close
        self._lock = threading.Lock()
        self._ser = None
        if not os.path.exists(port):
            raise GripperError(f"gripper port {port} does not exist: is the Arduino plugged in? Fix [gripper] port "
                               "in the rig file")
        try:
            self._ser = serial.Serial(port, self.baudrate, timeout=0.05, write_timeout=1.0)
        except (serial.SerialException, OSError) as e:
            if getattr(e, "errno", None) == 13 or "Permission denied" in str(e):
                raise GripperError(f"no permission to open gripper port {port} ({e}); add your user to the dialout "
                                   "group (sudo usermod -aG dialout $USER, then log in again)") from None
            raise GripperError(f"cannot open gripper port {port} ({e}); is another program holding it?") from None
        self.on: bool | None = None
        deadline = time.monotonic() + float(boot_timeout)
        while True:
            try:
                self.on = self._ask("?", "STATE", tries=1, timeout=0.25)
                break
            except GripperError as e:
                if time.monotonic() > deadline:
                    self._ser.close()
                    raise GripperError(f"gripper on {port} does not answer '?' within {boot_timeout:g} s: is the "
                                       f"i2j gripper sketch loaded, and at {self.baudrate} baud? (last: {e})") from None

    @classmethod
    def from_config(cls, cfg, **kw) -> "Gripper":
        """The gripper of a rig file's ``[gripper]`` table (``rig.rigfile.GripperConfig``)."""
        return cls(cfg.port, cfg.baudrate, **kw)

    def _ask(self, command: str, expect: str, *, tries: int | None = None, timeout: float | None = None) -> bool:
        tries = tries or self.retries
        timeout = self.timeout if timeout is None else timeout
        last = "no answer"
        if self._ser is None:
            raise GripperError(f"gripper on {self.port} is closed")
        with self._lock:
            for attempt in range(1, tries + 1):
                buf = b""
                try:
                    self._ser.reset_input_buffer()
                    self._ser.write((command + "\n").encode())
                    self._ser.flush()
                except _PORT_ERRORS as e:  # unplugged: a GripperError, not a traceback
                    raise GripperError(f"gripper on {self.port}: sending {command!r} failed ({e}); check the USB "
                                       "cable") from None
                deadline = time.monotonic() + timeout
                while time.monotonic() < deadline:
                    try:
                        buf += self._ser.read(64)
                    except _PORT_ERRORS as e:
                        raise GripperError(f"gripper on {self.port}: reading the answer to {command!r} failed ({e}); "
                                           "check the USB cable") from None
                    while b"\n" in buf:
                        line, buf = buf.split(b"\n", 1)
                        text = line.decode(errors="replace").strip()
                        if text.startswith("ERR"):
                            raise GripperError(f"gripper on {self.port} refused {command!r}: {text}")
                        if text.startswith(expect + " "):
                            value = text[len(expect) + 1:].strip()
                            if value in ("0", "1"):
                                return value == "1"
                            if value in ("G0", "G1"):
                                return value == "G1"
                        if text:
                            last = f"unexpected answer {text!r}"
                log.debug("gripper %s: %r try %d/%d: %s", self.port, command, attempt, tries, last)
        raise GripperError(f"gripper on {self.port}: {command!r} not acknowledged within {timeout:g} s after {tries} "
                           f"tries ({last}); check the USB cable and that the Arduino runs the i2j gripper sketch")

    def set(self, on: bool) -> None:
        """Open (True) or shut (False) the valve; returns once the Arduino acknowledged."""
        cmd = "G1" if on else "G0"
        got = self._ask(cmd, "OK")
        if got != bool(on):
            raise GripperError(f"gripper on {self.port} acknowledged {('G1' if got else 'G0')!r} to {cmd!r}")
        self.on = bool(on)

    def grip(self) -> None:
        self.set(True)

    def release(self) -> None:
        self.set(False)

    def state(self) -> bool:
        """The valve's state as the Arduino reports it."""
        self.on = self._ask("?", "STATE")
        return self.on

    def close(self) -> None:
        if self._ser is None:
            return
        try:
            if self.release_on_close:
                self.release()
        finally:
            self._ser.close()
            self._ser = None

    def __enter__(self) -> "Gripper":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
