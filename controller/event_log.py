"""The servo loop's events in memory: the newest ``EVENT_CAP`` kept, every one counted.

A loop says about 75 things a minute on the wall clock (each target, clipped commands, overruns,
the watchdog): a list of them all grows without end in a long run. :class:`EventLog` keeps the
newest :data:`EVENT_CAP` events (``{"t": s, "level": str, "kind": str, "text": str}``) and counts
every event by kind and by level, with the number dropped from memory, so that a summary still
says everything that happened. The recording (``rig.telemetry.Recorder``) keeps every event: the
loop logs each one there as it happens, whatever this log drops.

Kinds (the loop's own, ``controller.servo_loop``): ``target``, ``waypoint``, ``anchor``,
``timeout`` (a target not reached in its time), ``clip`` (a command clipped to a limit),
``overrun`` (a compute overrun), ``watchdog`` (a stop), ``hold`` (a joint that could not be
held), ``telemetry``, ``port`` (the adapter lost), ``note`` (the rig's and calibration's remarks
at the start).
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Sequence

EVENT_CAP = 1000  # events kept in memory (the newest); the recording keeps every one


class EventLog(Sequence):
    """The newest ``cap`` events, oldest first (a read-only sequence of dicts), with counts of all.

    Attributes:
        cap: events kept in memory.
        total: events logged since the loop was built.
        by_kind, by_level: ``{kind: n}``, ``{level: n}`` over every event logged (kept or dropped).
    """

    def __init__(self, cap: int = EVENT_CAP) -> None:
        if int(cap) < 1:
            raise ValueError(f"EventLog: cap {cap!r}; keep at least one event")
        self.cap = int(cap)
        self._kept: deque[dict] = deque(maxlen=self.cap)
        self.total = 0
        self.by_kind: Counter = Counter()
        self.by_level: Counter = Counter()

    def add(self, t: float, level: str, text: str, kind: str = "note") -> dict:
        """Log one event (``t`` in the loop clock's s); the oldest kept one leaves memory past the cap."""
        e = {"t": t, "level": level, "kind": kind, "text": text}
        self._kept.append(e)
        self.total += 1
        self.by_kind[kind] += 1
        self.by_level[level] += 1
        return e

    @property
    def dropped(self) -> int:
        """Events no longer in memory (the oldest; the recording has them)."""
        return self.total - len(self._kept)

    def __len__(self) -> int:
        return len(self._kept)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return list(self._kept)[i]
        return self._kept[i]

    def __iter__(self):
        return iter(self._kept)

    def counts(self) -> dict:
        """``{"total", "kept", "dropped", "cap", "by_kind", "by_level"}`` (plain dicts, for JSON)."""
        return {"total": self.total, "kept": len(self._kept), "dropped": self.dropped, "cap": self.cap,
                "by_kind": dict(sorted(self.by_kind.items())), "by_level": dict(sorted(self.by_level.items()))}
