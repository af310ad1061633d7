"""A device emulated on a pseudo-terminal: the base of the servo-bus and gripper emulators.

The real driver opens ``port`` (the slave end) as it would a USB adapter; the emulator answers on
the master end from a background thread. Both ends are in raw mode and the slave stays open here,
so the port keeps working between the driver's open and close (STYLE.md's pty note).
"""

from __future__ import annotations

import os
import threading
import tty


class PtyDevice:
    """Opens the pty and runs ``self._run`` (the subclass's answer loop) until :meth:`close`.

    Subclasses set their state first, then call ``super().__init__(name)``; ``_run`` reads
    ``self._master`` and returns once ``self._stop`` is set.
    """

    def __init__(self, name: str) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        tty.setraw(self._master)
        self._fds_open = True
        self.port = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"{name} {self.port}", daemon=True)
        self._thread.start()

    def _run(self) -> None:  # pragma: no cover - every subclass has its own
        raise NotImplementedError

    def hang_up(self) -> None:
        """Close both ends now (the driver's port sees the hang-up at once); each fd is closed once
        (a number closed twice may by then be another file's)."""
        self._stop.set()
        fds, self._fds_open = (self._master, self._slave) if self._fds_open else (), False
        for fd in fds:
            try:
                os.close(fd)
            except OSError:
                pass

    def close(self) -> None:
        self._stop.set()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=1.0)
        self.hang_up()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
