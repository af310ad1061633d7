"""Where the camera is blind: the σ thresholds that say so, and the loop's way into a blind zone.

**Thresholds** (rad). Four numbers on σ decide where the loop and calibration stop believing
the camera. They are not one threshold: they bound different quantities, for different uses, and
merging them changes what runs, so each is named here for what it means.

- :data:`BLIND_SIGMA` (0.2): a *reading* whose σ exceeds it says the picture cannot tell the
  joint (tendon slack); the filter then counts it as one reading in ``wide_inflation`` frames
  (``JointFilter(wide_sigma=)``, whose default it is). A sensor may carry its own
  (``sensor.blind_sigma``, from its checkpoint); :func:`blind_sigma` reads it.
- :data:`FEEDBACK_SIGMA` (0.1): an *estimate* (the filter's σ of q) less certain than this is
  not fed back by the law (``JointLaw(sigma_max=)``); the loop also fits its online static map
  and its anchors only from readings this sharp. Tighter than :data:`BLIND_SIGMA`: feedback and
  the map need a reading good enough to act on, not only one that is not blind.
- :data:`SEEN_SIGMA` (0.15): calibration counts a frame as seen when its σ is at most this
  (``controller.calibrate``: the window search, the fit), raised to 1.3 × the sensor's own good σ
  where the sensor states a larger σ everywhere (a cautious σ head) ...
- :data:`SEEN_SIGMA_CEILING` (0.5): ... but never above this: a sensor that claims more than
  0.5 rad everywhere is too poor to calibrate with.

Besides the σ thresholds, a sensor names its **blind zones** (``sensor.blind_zones``: joint
ranges where it was trained to say it cannot see, ``i2j train --slack``). :class:`BlindZones`
is the loop's way into a target inside one: stop at the zone's edge, anchor the static map there
on sharp readings, and go on by dead reckoning (``controller.servo_loop.ServoLoop``).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Iterable, Mapping

import numpy as np

from estimation.joint_filter import BLIND_SIGMA

#: rad: the law feeds back no estimate with a larger σ (``JointLaw.sigma_max``).
FEEDBACK_SIGMA = 0.1
#: rad: calibration's floor of the σ up to which a frame counts as seen.
SEEN_SIGMA = 0.15
#: rad: calibration's ceiling on that σ, however cautious the sensor's own σ.
SEEN_SIGMA_CEILING = 0.5

__all__ = ["BLIND_SIGMA", "FEEDBACK_SIGMA", "SEEN_SIGMA", "SEEN_SIGMA_CEILING", "BlindZones", "blind_sigma"]


def zone_holding(zones, name: str, q: float) -> tuple[float, float] | None:
    """The zone of joint ``name`` in ``zones`` (``{joint: [(lo, hi), ...]}``, rad, as a sensor's
    ``blind_zones``; None: none) that holds ``q`` (rad), or None."""
    return next(((lo, hi) for lo, hi in (zones or {}).get(name, ()) if lo <= q <= hi), None)


def blind_sigma(sensor) -> float:
    """The σ (rad) above which ``sensor``'s readings say it is blind: its ``blind_sigma`` (from its
    checkpoint) where it has one, else :data:`BLIND_SIGMA`."""
    v = getattr(sensor, "blind_sigma", None)
    return BLIND_SIGMA if v is None else float(v)


class BlindZones:
    """The loop's blind-zone state: each joint's zones, its latest readings and its anchors.

    Args:
        zones: ``{joint: [(lo, hi), ...]}`` (rad), the sensor's ``blind_zones`` (others ignored).
        joints: the loop's joints (readings are kept for these).
        margin: rad beyond a zone's edge where its waypoint lies; None turns waypoints off.
        frames: readings kept per joint for an anchor.
        anchor_joints: the joints that use waypoints and anchors (None: every joint).
    """

    def __init__(self, zones, joints: Iterable[str], margin: float | None = 0.75, frames: int = 1,
                 anchor_joints: Iterable[str] | None = None) -> None:
        joints = list(joints)
        if margin is not None and not (math.isfinite(margin) and margin > 0):
            raise ValueError(f"anchor_margin = {margin!r}: a positive number of rad, or None (off)")
        self.margin = margin
        self.anchor_joints = None if anchor_joints is None else set(anchor_joints)
        self.frames = max(1, int(frames))
        self.zones = {n: [(float(lo), float(hi)) for lo, hi in z] for n, z in (zones or {}).items()
                      if n in joints} if isinstance(zones, Mapping) else {}
        # each joint's latest readings (value, σ), for the anchor; the joints whose map is anchored
        self.readings = {n: deque(maxlen=self.frames) for n in joints}
        self.anchored: set[str] = set()

    def remember(self, m) -> None:
        """Keep each joint's reading (value, σ; NaN where missing) of measurement ``m``."""
        for n, buf in self.readings.items():
            buf.append((m.q.get(n, math.nan), m.sigma.get(n, math.nan)))

    def waypoint(self, name: str, q_now: float, target: float, limits) -> float | None:
        """Where joint ``name`` should stop on its way from ``q_now`` to ``target`` (rad): for a
        target inside a blind zone, the zone's edge ``margin`` outside it on ``q_now``'s side — or
        None (the target is seen, the joint is already in that zone or nearer to it than the
        waypoint, or the waypoint lies outside ``limits``, the joint's ``JointLimits``)."""
        m = self.margin
        if m is None or not (math.isfinite(q_now) and math.isfinite(target)):
            return None
        if self.anchor_joints is not None and name not in self.anchor_joints:
            return None
        for lo, hi in self.zones.get(name, ()):
            if not lo <= target <= hi or lo <= q_now <= hi:
                continue
            e = hi + m if q_now > hi else lo - m
            if not (math.isfinite(e) and limits.lo <= e <= limits.hi and (q_now - e) * (e - target) > 0):
                return None
            return e
        return None

    def anchor(self, name: str, law, command: float | None) -> float | None:
        """Shift the static map of ``law`` (joint ``name``'s ``JointLaw``) so that it passes
        through the joint's latest trusted readings at ``command`` (the present command, rad; the
        law's ``set_map``, which keeps the command) and clear its integrator. Returns the shift
        (rad), or None when there is no command yet or fewer than half the latest frames were read
        sharply enough for the law to trust."""
        buf = self.readings[name]
        good = [z for z, s in buf if math.isfinite(z) and math.isfinite(s) and s <= law.sigma_max]
        if command is None or len(good) < max(1, len(buf) // 2):
            return None
        delta = float(np.mean(good)) - law.plant.joint_of_command(command)
        law.set_map(law.plant.offset + delta, law.plant.gain)
        # the map now passes through the reading here: whatever the integrator held (the law keeps
        # the command through set_map by moving the shift into it) is superseded, and left in it
        # the rest of the move would carry it into the zone, where no feedback takes it out again
        law.x_i = 0.0
        self.anchored.add(name)
        return delta

    def zone_of(self, name: str, q: float) -> tuple[float, float] | None:
        """The blind zone of joint ``name`` that holds ``q`` (rad), or None."""
        return zone_holding(self.zones, name, q)

    def unanchor(self, q_now: Mapping[str, float], targets: Mapping[str, float], laws, maps) -> None:
        """Back to the online map's global fit (``maps``: ``{joint: StaticMapEstimator}``, into
        ``laws[joint].set_map``) for every anchored joint that leaves its zone (an anchor holds at
        that pose only; off it, the filter would take the map's shift there for a sensor bias)."""
        for n in list(self.anchored):
            z = self.zone_of(n, q_now[n])
            if z is not None and z == self.zone_of(n, targets[n]):
                continue  # from one blind target to another in the same zone: dead reckoning on
            if n in maps:
                laws[n].set_map(*maps[n].estimate)
            self.anchored.discard(n)
