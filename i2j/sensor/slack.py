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
required) a value map (:mod:`i2j.sensor.value_map`) is fitted *in the visible coordinate* (it removes
the network's compression there) and σ of v is calibrated; a reading is then taken back to the
joint by :func:`invert`: the posterior mean and σ of q given v̂ and σ_v — the reading shifted
outside the zones, the zone's mean with a σ of about its width / √12 at its point, and a smooth
passage between. Measured in docs/sensor.md ("Slack zones").

Here: the read-out (the visible coordinate, the inversion, a stored calibration checked and
applied); the zones' parsing and the calibration's fit are in :mod:`i2j.learn.slack_fit`.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from i2j.errors import CheckpointError
from i2j.sensor.value_map import apply_value_map, check_value_map

Zones = dict[str, list[tuple[float, float]]]


def visible(q: np.ndarray, zones: Sequence[tuple[float, float]]) -> np.ndarray:
    """The visible coordinate v(q) [N] (rad) of one joint's values ``q`` [N] (see the module docstring)."""
    q = np.asarray(q, float)
    v = q.copy()
    for lo, hi in zones:
        v -= np.clip(q, lo, hi) - float(np.clip(0.0, lo, hi))
    return v


#: points of the joint's range on which a reading of the visible coordinate is inverted
GRID_POINTS = 2048


def inside(x: np.ndarray, zones) -> np.ndarray:
    """Where the values ``x`` (rad) lie strictly inside one of ``zones``."""
    out = np.zeros(np.shape(x), bool)
    for zlo, zhi in zones:
        out |= (x > zlo) & (x < zhi)
    return out


def _grid(zones, span, points: int, zone_weight: float):
    """The inversion's grid of q [points], its visible coordinate, and the log prior (None: flat)."""
    q = np.linspace(float(span[0]), float(span[1]), int(points))
    logprior = None if zone_weight == 1.0 else np.where(inside(q, zones), math.log(zone_weight), 0.0)
    return q, visible(q, zones), logprior


def _posterior(v, sigma_v, q, vq, logprior, q2=None) -> tuple[np.ndarray, np.ndarray]:
    """Mean and σ [N] of q on the grid given readings ``v`` [N] with σ ``sigma_v`` [N]; ``q2``:
    ``q * q``, where the caller keeps it. One [N, points] array, worked in place (every frame
    pays for this), the weights normalised through their sums rather than divided each."""
    v = np.asarray(v, float).ravel()
    s = np.maximum(np.asarray(sigma_v, float).ravel(), 1e-6)
    logl = v[:, None] - vq[None, :]
    logl /= s[:, None]
    np.square(logl, out=logl)
    logl *= -0.5
    if logprior is not None:
        logl += logprior[None, :]
    logl -= logl.max(axis=1, keepdims=True)
    w = np.exp(logl, out=logl)
    total = w.sum(axis=1)
    mean = (w @ q) / total
    var = np.maximum((w @ (q * q if q2 is None else q2)) / total - mean * mean, 0.0)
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
        q, vq, logprior = _grid(zones, tuple(cal["span"]), GRID_POINTS, float(cal.get("zone_weight", 1.0)))
        self._grid = (q, vq, logprior, q * q)

    def __call__(self, v_raw: np.ndarray, sigma_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        vv = apply_value_map(np.asarray(v_raw, float), self.x, self.y)
        return _posterior(vv, np.asarray(sigma_raw, float) * self.scale, *self._grid)


def serve(v_raw: np.ndarray, sigma_raw: np.ndarray, cal: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """:class:`SlackReader` ``(cal)`` applied once (training; the sensor keeps its reader)."""
    return SlackReader(cal)(v_raw, sigma_raw)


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
