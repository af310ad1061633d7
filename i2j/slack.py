"""Slack zones: stretches of a joint over which the picture does not change, and the network's
*visible coordinate* that collapses them.

A tendon-driven joint has stretches where its spool turns and the arm does not move (the tendon
is slack, or the disks have closed up): the simulated arm's joint b over 0 ≤ b ≤ 1.75 rad and
b ≤ −3.6 rad (``rig.sim.slack_zones()``); the real photographs show the same. Every picture of
such a stretch is the same picture, so a network trained on b itself must jump by the zone's
width where the arm leaves it — a step a smooth network can only learn as a slope, which leaves
errors of a few tenths of a radian on either side of the zone (measured on the simulated rig:
0.25 rad MAE in b ∈ [−0.5, 0), 0.13 in [1.75, 2.5)) and spends the fit on samples it cannot read.

With zones given (``i2j train --slack``), the network learns instead the coordinate the picture
does show::

    v(q) = q − Σ_zones ( clip(q, lo, hi) − clip(0, lo, hi) )      (rad)

— q with each zone shrunk to a point (v is continuous, non-decreasing and, outside the zones,
q shifted by the widths of the zones between 0 and q). On held-out frames (a validation set is
required) a value map (:mod:`i2j.value_map`) is fitted *in the visible coordinate* (it removes
the network's compression there) and σ of v is calibrated; a reading is then taken back to the
joint by :func:`invert`: the posterior mean and σ of q given v̂ and σ_v — the reading shifted
outside the zones, the zone's mean with a σ of about its width / √12 at its point, and a smooth
passage between. Measured in docs/sensor.md ("Slack zones").
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from i2j.errors import CheckpointError, TrainError
from i2j.value_map import apply_value_map, check_value_map

Zones = dict[str, list[tuple[float, float]]]


def check_zones(zones: Mapping[str, Sequence[Sequence[float]]], joints: Sequence[str]) -> Zones:
    """``{joint: [(lo, hi), ...]}`` checked: known joints, lo < hi (rad; ±inf allowed), no overlaps."""
    out: Zones = {}
    for name, zs in (zones or {}).items():
        if name not in joints:
            raise TrainError(f"--slack names joint {name!r}; the data set's joints are {list(joints)}")
        cleaned = []
        for z in zs:
            try:
                lo, hi = (float(v) for v in z)
            except (TypeError, ValueError):
                raise TrainError(f"--slack {name}: zone {z!r} is not a pair LO:HI of numbers (rad)") from None
            if math.isnan(lo) or math.isnan(hi) or not lo < hi:
                raise TrainError(f"--slack {name}: zone {lo:g}:{hi:g} needs LO < HI (rad)")
            cleaned.append((lo, hi))
        cleaned.sort()
        for (_, h0), (l1, _) in zip(cleaned, cleaned[1:]):
            if l1 < h0:
                raise TrainError(f"--slack {name}: zones overlap around {l1:g} rad; give each stretch once")
        if cleaned:
            out[name] = cleaned
    return out


def parse_slack(specs: Sequence[str] | None, joints: Sequence[str]) -> Zones:
    """``--slack`` options → zones. Each spec is ``JOINT=LO:HI[,LO:HI...]`` (rad; ``-inf``/``inf``
    allowed) or ``sim`` (the simulated arm's zones, ``rig.sim.slack_zones()``)."""
    zones: dict[str, list] = {}
    for spec in specs or []:
        spec = spec.strip()
        if spec == "sim":
            from rig.sim.arm import slack_zones

            for n, zs in slack_zones().items():
                if zs and n in joints:
                    zones.setdefault(n, []).extend(zs)
            continue
        name, sep, rest = spec.partition("=")
        if not sep or not rest:
            raise TrainError(f"--slack {spec!r}: write JOINT=LO:HI[,LO:HI...] (rad), e.g. b=0:1.75,-inf:-3.6, or 'sim'")
        for part in rest.split(","):
            lo, sep, hi = part.partition(":")
            if not sep:
                raise TrainError(f"--slack {spec!r}: zone {part!r} is not LO:HI (rad)")
            try:
                zones.setdefault(name.strip(), []).append((float(lo), float(hi)))
            except ValueError:
                raise TrainError(f"--slack {spec!r}: zone {part!r} is not two numbers LO:HI (rad)") from None
    return check_zones(zones, joints)


def visible(q: np.ndarray, zones: Sequence[tuple[float, float]]) -> np.ndarray:
    """The visible coordinate v(q) [N] (rad) of one joint's values ``q`` [N] (see the module docstring)."""
    q = np.asarray(q, float)
    v = q.copy()
    for lo, hi in zones:
        v -= np.clip(q, lo, hi) - float(np.clip(0.0, lo, hi))
    return v


def visible_labels(Y: np.ndarray, joints: Sequence[str], zones: Zones) -> np.ndarray:
    """Labels ``Y`` [N, J] (rad) with each joint that has zones replaced by its visible coordinate."""
    out = np.array(Y, float, copy=True)
    for j, name in enumerate(joints):
        if zones.get(name) and len(out):
            out[:, j] = visible(out[:, j], zones[name])
    return out


#: points of the joint's range on which a reading of the visible coordinate is inverted
GRID_POINTS = 2048
#: zone weights :func:`choose_zone_weight` tries, largest first
ZONE_WEIGHTS = (1.0, 0.3, 0.1, 0.03, 0.01)
#: share of a zone's held-out errors its readings' 2σ must hold for a zone weight to be taken
ZONE_COVER = 0.94


def _inside(x: np.ndarray, zones) -> np.ndarray:
    """Where the values ``x`` (rad) lie strictly inside one of ``zones``."""
    out = np.zeros(np.shape(x), bool)
    for zlo, zhi in zones:
        out |= (x > zlo) & (x < zhi)
    return out


def _grid(zones, span, points: int, zone_weight: float):
    """The inversion's grid of q [points], its visible coordinate, and the log prior (None: flat)."""
    q = np.linspace(float(span[0]), float(span[1]), int(points))
    logprior = None if zone_weight == 1.0 else np.where(_inside(q, zones), math.log(zone_weight), 0.0)
    return q, visible(q, zones), logprior


def _posterior(v, sigma_v, q, vq, logprior) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(v, float).ravel()
    s = np.maximum(np.asarray(sigma_v, float).ravel(), 1e-6)
    logl = -0.5 * ((v[:, None] - vq[None, :]) / s[:, None]) ** 2
    if logprior is not None:
        logl = logl + logprior[None, :]
    w = np.exp(logl - logl.max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    mean = w @ q
    var = np.maximum(w @ (q * q) - mean * mean, 0.0)
    # never surer than the reading itself, nor than the grid can resolve
    return mean, np.sqrt(var + ((q[-1] - q[0]) / len(q)) ** 2)


def invert(v: np.ndarray, sigma_v: np.ndarray, zones: Sequence[tuple[float, float]],
           span: tuple[float, float], points: int = GRID_POINTS,
           zone_weight: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Readings of the visible coordinate back to the joint: ``(q [N], σ_q [N])``, rad.

    The posterior of q given a reading ``v`` [N] with σ ``sigma_v`` [N] (rad), under a prior over
    ``span`` (the joint's training range) that is flat outside the zones and ``zone_weight`` times
    that inside them (1: flat everywhere): its mean and standard deviation on a grid of
    ``points``. Away from a zone's point this is the shifted reading with σ_v; at the point it is
    the zone's mean with about its width / √12 (nothing in the picture tells where in the zone
    the joint is); in between it moves smoothly from one to the other, as the evidence does. A
    zone holds much prior mass at one value of v, so under a flat prior a reading near the zone's
    edge is pulled into the zone; a smaller ``zone_weight`` keeps such readings outside
    (:func:`choose_zone_weight`).
    """
    return _posterior(v, sigma_v, *_grid(zones, span, points, zone_weight))


class SlackReader:
    """A slack joint's calibration (``calibration[joint]["slack"]`` of a checkpoint: ``zones``,
    ``value_map`` in the visible coordinate, ``sigma_scale_v``, ``span``, ``zone_weight``) made
    ready once — knots as arrays, the inversion's grid and prior — so that each frame only pays
    for its posterior. ``reader(v_raw [N], σ_raw [N])`` → ``(q [N], σ_q [N])`` (rad), the network's
    output through the value map and :func:`invert`, before the joint's σ scale and bands."""

    def __init__(self, cal: Mapping) -> None:
        self.x = np.asarray(cal["value_map"]["x"], float)
        self.y = np.asarray(cal["value_map"]["y"], float)
        self.scale = float(cal["sigma_scale_v"])
        zones = [tuple(z) for z in cal["zones"]]
        self.zones = [(float(lo), float(hi)) for lo, hi in zones]
        self._grid = _grid(zones, tuple(cal["span"]), GRID_POINTS, float(cal.get("zone_weight", 1.0)))

    def __call__(self, v_raw: np.ndarray, sigma_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        vv = apply_value_map(np.asarray(v_raw, float), self.x, self.y)
        return _posterior(vv, np.asarray(sigma_raw, float) * self.scale, *self._grid)


def serve(v_raw: np.ndarray, sigma_raw: np.ndarray, cal: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """:class:`SlackReader` ``(cal)`` applied once (training; the sensor keeps its reader)."""
    return SlackReader(cal)(v_raw, sigma_raw)


def choose_zone_weight(vv: np.ndarray, sigma_v: np.ndarray, truth: np.ndarray, zones, span,
                       min_inside: int = 20) -> tuple[float, float | None]:
    """The zone weight for :func:`invert`, from held-out readings ``vv`` (through the value map),
    their σ_v and the joint's true values [n] (rad): the smallest of :data:`ZONE_WEIGHTS` whose
    readings of samples inside a zone keep 2σ_q around at least :data:`ZONE_COVER` of their
    errors — readings outside the zones as sharp as the data allow, readings inside still honest.
    ``(1.0, None)`` with fewer than ``min_inside`` such samples. Returns (weight, its coverage)."""
    truth = np.asarray(truth, float)
    inside = _inside(truth, zones)
    if inside.sum() < min_inside:
        return 1.0, None
    best = (1.0, None)
    for w in ZONE_WEIGHTS:
        q, sq = invert(vv[inside], sigma_v[inside], zones, span, zone_weight=w)
        cover = float(np.mean(np.abs(q - truth[inside]) <= 2 * sq))
        if cover < ZONE_COVER:
            break
        best = (w, cover)
    return best


def check_slack_calibration(cal, what: str) -> dict:
    """A checkpoint's ``calibration[joint]["slack"]``, checked; :class:`CheckpointError` if malformed."""
    try:
        zones = [(float(a), float(b)) for a, b in cal["zones"]]
        span = (float(cal["span"][0]), float(cal["span"][1]))
        scale = float(cal["sigma_scale_v"])
        check_value_map(cal["value_map"], f"{what}: value_map")
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(f"{what} is not a slack calibration (zones, span, sigma_scale_v, value_map): "
                              "the file is damaged or not from 'i2j train'") from None
    weight = cal.get("zone_weight", 1.0) if hasattr(cal, "get") else 1.0
    if not (zones and span[0] < span[1] and math.isfinite(scale) and scale > 0
            and isinstance(weight, (int, float)) and 0 < weight <= 1):
        raise CheckpointError(f"{what} is malformed (zones {zones}, span {span}, sigma_scale_v {scale}, "
                              f"zone_weight {weight!r}): "
                              "the file is damaged or not from 'i2j train'")
    return dict(cal)
