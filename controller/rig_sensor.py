"""The sensor as the rig wires its joints.

A rig may wire a subset of the joints a model reads (the paper's rig: joint b alone, with the
shipped ``sim`` model, which reads a and b). The model's other readings are then ignored: the
loop sees a sensor of the rig's joints alone (:class:`RigSensor`), and says once, in its events,
which readings it ignores (:func:`ignored_note`). A rig joint the model cannot read is refused
before anything moves (:func:`check_sensor_joints`, ``TargetError``, exit status 2).
"""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

from controller.limits import TargetError


def unread_joints(sensor, joints: list[str]) -> list[str]:
    """The joints of ``joints`` that ``sensor`` does not read, in ``joints``' order (none where the
    sensor names no joints). The one sensor-joint check: the loop, replay and calibrate use it."""
    read = getattr(sensor, "joints", None)
    return [] if read is None else [n for n in joints if n not in read]


def check_sensor_joints(sensor, joints: list[str]) -> None:
    """Raise ``TargetError`` where the sensor measures none of some rig joint."""
    missing = unread_joints(sensor, joints)
    if missing:
        raise TargetError(f"the sensor model measures joints {list(sensor.joints)}, the rig has {list(joints)}: "
                          f"no reading for {missing}; use a model trained on this rig's joints")


def ignored_joints(sensor, joints: list[str]) -> list[str]:
    """The joints ``sensor`` reads that the rig (``joints``) does not wire, in the sensor's order."""
    return [n for n in getattr(sensor, "joints", joints) if n not in joints]


def ignored_note(sensor, joints: list[str]) -> str | None:
    """The one event that says which of the model's readings a rig of ``joints`` ignores, or None."""
    extra = ignored_joints(sensor, joints)
    if not extra:
        return None
    return (f"the model reads joints {list(sensor.joints)}; this rig wires {list(joints)}: its readings of "
            f"{extra} are ignored")


class RigSensor:
    """``sensor`` restricted to the rig's ``joints`` (each of which it must read): ``measure``
    returns the same reading with only those joints' values and σ; ``blind_zones`` likewise;
    everything else (``blind_sigma``, ``name``, ``preprocess`` ...) is the sensor's."""

    def __init__(self, sensor, joints: list[str]) -> None:
        check_sensor_joints(sensor, joints)
        self.sensor = sensor
        self.joints = [n for n in sensor.joints if n in joints]
        self.ignored = ignored_joints(sensor, joints)

    def measure(self, frame):
        m = self.sensor.measure(frame)
        q = {n: v for n, v in m.q.items() if n in self.joints}
        sigma = {n: v for n, v in m.sigma.items() if n in self.joints}
        if dataclasses.is_dataclass(m):
            return dataclasses.replace(m, q=q, sigma=sigma)
        return SimpleNamespace(**{**vars(m), "q": q, "sigma": sigma})

    @property
    def blind_zones(self):
        zones = getattr(self.sensor, "blind_zones", None)
        return None if zones is None else {n: z for n, z in zones.items() if n in self.joints}

    def __getattr__(self, item):
        if item == "sensor":  # not yet set (copy, pickle): no recursion
            raise AttributeError(item)
        return getattr(self.sensor, item)

    def __repr__(self) -> str:
        return f"RigSensor({self.sensor!r}, joints={self.joints})"


def sensor_for_rig(sensor, joints: list[str]):
    """``sensor`` itself where it reads exactly the rig's ``joints``, else a :class:`RigSensor`
    of them; ``TargetError`` where it cannot read one of them."""
    if ignored_joints(sensor, joints):
        return RigSensor(sensor, joints)  # which checks
    check_sensor_joints(sensor, joints)
    return sensor
