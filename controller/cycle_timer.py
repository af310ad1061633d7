"""The loop's clock and timing: what a frame's sections took, and the latency charged to a
simulated clock.

- :class:`MonotonicClock`: the wall clock for real rigs (``time.monotonic``); a simulated rig
  brings its own (``rig.sim.SimClock``, ``realtime = False``).
- :class:`SectionTimer`: durations per named section (camera wait, sensor, filter, control, servo
  I/O, telemetry) and per frame the *compute* (sensor + filter + control + telemetry); its
  ``summary()`` gives p50 / p99 / mean in ms. Samples are kept as 8-byte doubles
  (``array('d')``, not Python floats: 56 bytes a frame, not about 270), the newest
  :data:`MAX_SAMPLES` of each section (2.4 hours at 30 fps; at most about 15 MB for the seven).
- :func:`compute_latency_for` / :func:`charge`: with a simulated clock the loop charges a
  sensing-to-command latency between the image and the command, a fixed number of seconds (the
  design's compute budget by default, so results do not depend on what else the machine runs) or
  ``"measured"`` (the sensor's measured time); a real clock is charged nothing.
"""

from __future__ import annotations

import math
import time
from array import array

import numpy as np

SECTIONS = ("camera", "sensor", "filter", "control", "servo", "telemetry")
COMPUTE = ("sensor", "filter", "control", "telemetry")


class MonotonicClock:
    """Wall clock for real rigs: ``time.monotonic``."""

    realtime = True

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, dt: float) -> None:
        if dt > 0:
            time.sleep(dt)


def is_simulated(clock) -> bool:
    """Whether ``clock`` runs simulated time (``realtime`` False)."""
    return not getattr(clock, "realtime", True)


def compute_latency_for(clock, compute_latency: float | str) -> float | str:
    """The latency to charge ``clock`` per frame: ``compute_latency`` (s ≥ 0, or "measured") on a
    simulated clock, 0 on a real one. Raises ``ValueError`` for anything else."""
    if compute_latency != "measured" and not (isinstance(compute_latency, (int, float)) and compute_latency >= 0):
        raise ValueError(f"compute_latency = {compute_latency!r}: seconds ≥ 0 or 'measured'")
    return compute_latency if is_simulated(clock) else 0.0


def charge(clock, compute_latency: float | str, measured: float) -> None:
    """Let ``clock`` run for the frame's compute: ``measured`` s where ``compute_latency`` is
    "measured", else ``compute_latency`` s (nothing for 0)."""
    if compute_latency == "measured":
        clock.sleep(measured)
    elif compute_latency:
        clock.sleep(float(compute_latency))


def _percentiles(a: np.ndarray) -> dict:
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "mean_ms": float(a.mean())}


#: samples kept per section (the newest; the oldest half is dropped when full): 2.4 h at 30 fps, 2 MB a section
MAX_SAMPLES = 1 << 18


class SectionTimer:
    """Durations per named section (s); ``summary()`` gives p50/p99 in ms over the samples kept
    (the newest :data:`MAX_SAMPLES` of each; ``dropped`` counts the frames' compute samples let go)."""

    def __init__(self, sections=SECTIONS, max_samples: int = MAX_SAMPLES) -> None:
        self.max_samples = max(2, int(max_samples))
        self.samples: dict[str, array] = {s: array("d") for s in sections}
        self.compute = array("d")
        self.dropped = 0

    def _keep(self, a: array, seconds: float) -> None:
        a.append(seconds)
        if len(a) > self.max_samples:
            del a[: len(a) // 2]

    def add(self, section: str, seconds: float) -> None:
        self._keep(self.samples.setdefault(section, array("d")), seconds)

    def add_frame(self, sensor: float, filter: float, control: float, telemetry: float) -> float:
        """One frame's compute sections (s) and their sum, the frame's compute (returned, s)."""
        self.add("sensor", sensor)
        self.add("filter", filter)
        self.add("control", control)
        self.add("telemetry", telemetry)
        n, compute = len(self.compute), sensor + filter + control + telemetry
        self._keep(self.compute, compute)
        self.dropped += n + 1 - len(self.compute)
        return compute

    def summary(self) -> dict:
        out = {}
        for s, v in self.samples.items():
            if v:
                out[s] = _percentiles(np.asarray(v) * 1e3)
        if self.compute:
            a = np.asarray(self.compute) * 1e3
            out["compute"] = _percentiles(a)
            tel = np.asarray(self.samples.get("telemetry") or [0.0]) * 1e3
            out["telemetry_share"] = float(tel.sum() / max(a.sum(), 1e-12)) if len(tel) == len(a) else math.nan
            if len(tel) == len(a):
                out["compute_without_telemetry"] = _percentiles(a - tel)
        return out
