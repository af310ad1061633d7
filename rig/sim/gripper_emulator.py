"""An emulated gripper Arduino on a pseudo-terminal (the line protocol of ``rig.gripper``).

``GripperEmulator().port`` is a device path for ``rig.gripper.Gripper``. Faults: ``silent = True``
(no answers), ``refuse = "text"`` (answers ``ERR text``), ``boot_delay`` s during which the board
ignores everything (an Arduino resetting when the port opens), ``reply_delay`` s before each answer.
"""

from __future__ import annotations

import os
import select
import time

from rig.sim.pty_device import PtyDevice


class GripperEmulator(PtyDevice):
    def __init__(self, *, boot_delay: float = 0.0, reply_delay: float = 0.0):
        self.on = False
        self.silent = False
        self.refuse: str | None = None
        self.boot_delay, self.reply_delay = boot_delay, reply_delay
        self.commands: list[str] = []
        self._booted_at = time.monotonic() + boot_delay
        super().__init__("gripper-emulator")

    def _answer(self, line: str) -> str | None:
        if line == "G1":
            self.on = True
            return "OK G1"
        if line == "G0":
            self.on = False
            return "OK G0"
        if line == "?":
            return f"STATE {int(self.on)}"
        return f"ERR unknown command {line!r}"

    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([self._master], [], [], 0.05)
                if not r:
                    continue
                buf += os.read(self._master, 256)
            except OSError:
                return
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                line = raw.decode(errors="replace").strip()
                if not line or time.monotonic() < self._booted_at:
                    continue
                self.commands.append(line)
                if self.silent:
                    continue
                reply = f"ERR {self.refuse}" if self.refuse and line != "?" else self._answer(line)
                if self.reply_delay:
                    time.sleep(self.reply_delay)
                try:
                    os.write(self._master, (reply + "\r\n").encode())
                except OSError:
                    return

