"""Slack zones on the learning side (:mod:`i2j.sensor.slack` says what they are and reads them
out): the zones as ``--slack`` gives them, the labels in the visible coordinate, and the fit of a
slack joint's calibration (value map, σ in the visible coordinate, the inversion's zone weight)."""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from i2j.errors import TrainError
from i2j.learn.sigma_fit import calibrate
from i2j.learn.value_map_fit import fit_value_map
from i2j.sensor.slack import Zones, inside, invert, visible
from i2j.sensor.value_map import apply_value_map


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


def visible_labels(Y: np.ndarray, joints: Sequence[str], zones: Zones) -> np.ndarray:
    """Labels ``Y`` [N, J] (rad) with each joint that has zones replaced by its visible coordinate."""
    out = np.array(Y, float, copy=True)
    for j, name in enumerate(joints):
        if zones.get(name) and len(out):
            out[:, j] = visible(out[:, j], zones[name])
    return out


#: zone weights :func:`choose_zone_weight` tries, largest first
ZONE_WEIGHTS = (1.0, 0.3, 0.1, 0.03, 0.01)
#: share of a zone's held-out errors its readings' 2σ must hold for a zone weight to be taken
ZONE_COVER = 0.94


def choose_zone_weight(vv: np.ndarray, sigma_v: np.ndarray, truth: np.ndarray, zones, span,
                       min_inside: int = 20) -> tuple[float, float | None]:
    """The zone weight for :func:`invert`, from held-out readings ``vv`` (through the value map),
    their σ_v and the joint's true values [n] (rad): the smallest of :data:`ZONE_WEIGHTS` whose
    readings of samples inside a zone keep 2σ_q around at least :data:`ZONE_COVER` of their
    errors — readings outside the zones as sharp as the data allow, readings inside still honest.
    ``(1.0, None)`` with fewer than ``min_inside`` such samples. Returns (weight, its coverage)."""
    truth = np.asarray(truth, float)
    within = inside(truth, zones)
    if within.sum() < min_inside:
        return 1.0, None
    best = (1.0, None)
    for w in ZONE_WEIGHTS:
        q, sq = invert(vv[within], sigma_v[within], zones, span, zone_weight=w)
        cover = float(np.mean(np.abs(q - truth[within]) <= 2 * sq))
        if cover < ZONE_COVER:
            break
        best = (w, cover)
    return best


def fit_slack(v: np.ndarray, s: np.ndarray, truth: np.ndarray, zones, train_labels: np.ndarray, knots: int) -> dict:
    """A slack joint's calibration (:mod:`i2j.sensor.slack`) from validation readings of the visible
    coordinate ``v``, ``s`` [n] and the joint's true values [n] (rad): a value map and σ's scale in
    the visible coordinate, the zones, the span of the training labels and the zone weight (the
    inversion's prior, :func:`i2j.sensor.slack.choose_zone_weight`)."""
    vt = visible(truth, zones)
    vmap = fit_value_map(v, vt, knots)
    vv = apply_value_map(v, np.asarray(vmap["x"]), np.asarray(vmap["y"]))
    scale_v = calibrate(vv[:, None], s[:, None], vt[:, None], ["v"], on="validation")["v"]["sigma_scale"]
    span = [float(min(train_labels.min(), truth.min())), float(max(train_labels.max(), truth.max()))]
    weight, cover = choose_zone_weight(vv, s * scale_v, truth, zones, span)
    return {"zones": [[float(a), float(b)] for a, b in zones], "span": span, "value_map": vmap,
            "sigma_scale_v": float(scale_v), "zone_weight": float(weight), "zone_cover_2s": cover}
