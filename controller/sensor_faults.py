"""The sensor's side of an injected fault plan (``rig.faults``): slow readings and NaN readings.

The rig cannot touch the sensor (``rig`` never imports ``i2j``), so the plan's sensor windows
(``slow@T:S[,D]``, ``nan@T[:D]``) act here: :func:`faulty_sensor` wraps the loop's sensor when the
open rig runs a plan with such faults (``controller.servo_loop.build_loop``).
"""

from __future__ import annotations

import math
import time

from rig.faults import SENSOR_KINDS


class FaultySensor:
    """``sensor`` whose readings take ``S`` s longer (``slow``) or are NaN (``nan``) in the plan's
    windows; every other attribute is the sensor's own. ``stats`` counts the readings touched."""

    def __init__(self, sensor, schedule) -> None:
        self.sensor, self.schedule = sensor, schedule
        self.stats = {"slow": 0, "nan": 0}

    def __getattr__(self, name):
        if name == "sensor":  # not yet set (copy, pickle): no recursion
            raise AttributeError(name)
        return getattr(self.sensor, name)

    def measure(self, frame):
        slow = self.schedule.active(("slow",))
        if slow is not None:
            self.stats["slow"] += 1
            time.sleep(float(slow.seconds))
        m = self.sensor.measure(frame)
        if self.schedule.active(("nan",)) is not None:
            from dataclasses import replace

            self.stats["nan"] += 1
            m = replace(m, q={n: math.nan for n in m.q})
        return m


def faulty_sensor(sensor, rig):
    """``sensor``, behind :class:`FaultySensor` where the rig runs a plan with sensor faults."""
    schedule = getattr(rig, "faults", None)
    if schedule is None or not schedule.has(SENSOR_KINDS):
        return sensor
    return FaultySensor(sensor, schedule)
