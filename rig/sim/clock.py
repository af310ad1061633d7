"""The simulated rig's clock: simulated time (jumps, for tests and benchmarks) or real time (demos).

Everything of the simulated rig reads time from one :class:`SimClock`. Simulated servos advance
lazily to ``clock.now()`` when they are called, and the simulated camera samples the arm at its
exposure times through :meth:`SimClock.at`, so a consumer that runs in simulated time sees exactly
what it would see in real time, only faster.
"""

from __future__ import annotations

import heapq
import itertools
import time
from typing import Callable


class SimClock:
    """Seconds since the clock was made.

    Args:
        realtime: False (default): time stands still until someone sleeps, and ``sleep`` jumps.
            True: time is ``time.monotonic()`` since construction, and ``sleep`` really sleeps.

    Scheduled callbacks (:meth:`at`) run in time order whenever time passes their due time: during
    ``sleep``/``sleep_until``, and (in real time) at the start of ``now()``. While a callback runs,
    ``now()`` returns its due time, so lazy simulated parts advance exactly to that instant.
    Not thread-safe: one thread drives a simulated rig.
    """

    def __init__(self, realtime: bool = False) -> None:
        self.realtime = bool(realtime)
        self._t0 = time.monotonic()
        self._sim = 0.0
        self._events: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._in_event: float | None = None

    # -- time ----------------------------------------------------------------------------------
    @property
    def origin(self) -> float:
        """The ``time.monotonic()`` value (s) at which a real-time clock reads 0: subtract it from a
        monotonic timestamp (a real camera's frame time) to put it on this clock."""
        return self._t0

    def _raw(self) -> float:
        return (time.monotonic() - self._t0) if self.realtime else self._sim

    def now(self) -> float:
        """The current time, s."""
        if self._in_event is not None:
            return self._in_event
        t = self._raw()
        if self._events and self._events[0][0] <= t:
            self._run_due(t)
        return t

    def sleep(self, dt: float) -> None:
        """Let ``dt`` seconds pass (negative or zero: no wait)."""
        self.sleep_until(self.now() + max(0.0, float(dt)))

    def sleep_until(self, t: float) -> None:
        """Let time pass until ``t`` (s); returns at once if ``t`` is already past."""
        if self._in_event is not None:
            raise RuntimeError("a clock callback may not sleep")
        t = float(t)
        if self.realtime:
            while True:
                now = self.now()
                if now >= t:
                    return
                nxt = self._events[0][0] if self._events else t
                time.sleep(max(0.0, min(t, nxt) - now))
        else:
            self._run_due(t)
            if t > self._sim:
                self._sim = t

    # -- callbacks -----------------------------------------------------------------------------
    def at(self, t: float, fn: Callable[[], None]) -> None:
        """Call ``fn()`` when time reaches ``t`` (s); a time already past runs at the next clock call."""
        heapq.heappush(self._events, (float(t), next(self._seq), fn))

    def _run_due(self, t: float) -> None:
        while self._events and self._events[0][0] <= t:
            due, _, fn = heapq.heappop(self._events)
            if not self.realtime and due > self._sim:
                self._sim = due
            self._in_event = max(due, self._sim) if not self.realtime else due
            try:
                fn()
            finally:
                self._in_event = None
