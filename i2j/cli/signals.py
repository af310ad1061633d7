"""Stopping a command that can move a servo: SIGTERM, SIGINT and SIGHUP become one exception.

The one place that decides what a signal means (ros2_control's rule: not every caller). While a
servo-moving command runs (``servo``, ``demo``, ``calibrate``, ``dataset acquire``, ``rig move``,
``bench``), :func:`stop_on_signals` turns the first of these signals into :class:`Stopped`, raised
in the main thread wherever it is. Every part that can move a servo is released in ``finally`` /
``with`` (``rig.assembly.Rig.close``: torque off on every servo, or holding where the rig file says
``[rig] on_stop = "hold"``; a recording closed with its footer), so a signal ends a command as a
normal close does. A second signal during that shutdown is noted and ignored: it cannot cut the
shutdown short. The command line then exits 128 + the signal's number (143, 130, 129) with one
line on stderr and no traceback.
"""

from __future__ import annotations

import contextlib
import os
import signal

SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


class Stopped(BaseException):
    """A stop signal arrived (a BaseException, as KeyboardInterrupt: ``except Exception`` lets it pass)."""

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        self.name = signal.Signals(self.signum).name
        self.exit_code = 128 + self.signum
        super().__init__(f"stopped by {self.name}")


@contextlib.contextmanager
def stop_on_signals():
    """While inside: the first SIGTERM/SIGINT/SIGHUP raises :class:`Stopped`; later ones are ignored
    (the shutdown it started runs to its end). The previous handlers come back on the way out."""
    state: dict[str, int | None] = {"first": None, "later": 0, "active": True}
    old: dict = {}

    def handler(signum, frame):
        if not state["active"]:
            # left behind in a chain (a recorder's handler installed meanwhile calls this one):
            # act as the handler that was there before
            prev = old.get(signum, signal.SIG_DFL)
            if callable(prev):
                return prev(signum, frame)
            if prev == signal.SIG_IGN:
                return
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        if state["first"] is not None:
            state["later"] += 1  # shutting down already: finish it
            return
        state["first"] = signum
        raise Stopped(signum)

    for s in SIGNALS:
        try:
            old[s] = signal.signal(s, handler)
        except (ValueError, OSError):  # not the main thread (a test harness): nothing to install
            pass
    try:
        yield state
    finally:
        state["active"] = False
        for s, h in old.items():
            if signal.getsignal(s) is handler:
                signal.signal(s, h)
