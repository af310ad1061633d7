"""Joint limits: the range a joint may be driven over and how fast its command may move.

The loop enforces them on every command, independently of the control law (which has its own
saturation): a wrong model or a bad estimate can make the law ask for anything, the limits never
let it through. A target outside them is refused before anything moves (:class:`TargetError`,
exit status 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping


class TargetError(ValueError):
    """A target names an unknown joint, is not a number, or lies outside the joint's limits (exit 2)."""

    exit_code = 2


@dataclass(frozen=True)
class JointLimits:
    """One joint's limits: ``lo``..``hi`` rad, command speed at most ``rate`` rad/s."""

    name: str
    lo: float
    hi: float
    rate: float = math.inf

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.lo < self.hi):
            raise ValueError(f"joint {self.name!r}: limits {self.lo} .. {self.hi} rad must be finite with min < max")
        if not self.rate > 0:
            raise ValueError(f"joint {self.name!r}: rate limit {self.rate} rad/s must be > 0")

    def clip(self, q: float) -> float:
        return min(max(q, self.lo), self.hi)

    def contains(self, q: float) -> bool:
        return self.lo <= q <= self.hi


def limits_from_rig(cfg, rate_factor: float = 1.5, plants: Mapping | None = None) -> dict[str, JointLimits]:
    """Limits of every joint of a ``rig.rigfile.RigConfig``: the rig file's min/max, and a command
    rate of ``rate_factor`` × the joint's speed limit (from ``plants[name].max_speed`` when given,
    else the nominal plant's)."""
    from controller.plant import ServoPlant

    out = {}
    for j in cfg.joints:
        plant = (plants or {}).get(j.name) or ServoPlant.nominal(j)
        out[j.name] = JointLimits(j.name, float(j.min), float(j.max), rate_factor * plant.max_speed)
    return out


def as_limits(limits: Mapping) -> dict[str, JointLimits]:
    """Accept ``{name: JointLimits}`` or ``{name: (lo, hi)}`` / ``(lo, hi, rate)``."""
    out = {}
    for n, v in limits.items():
        out[n] = v if isinstance(v, JointLimits) else JointLimits(n, *map(float, v))
    return out


def parse_targets(text: str) -> dict[str, float]:
    """``"a=0.5,b=-1"`` → ``{"a": 0.5, "b": -1.0}`` (rad)."""
    out: dict[str, float] = {}
    for part in (p.strip() for p in str(text).split(",")):
        if not part:
            continue
        name, sep, val = part.partition("=")
        if not sep or not name.strip():
            raise TargetError(f"target {part!r}: write NAME=Q (rad), several as a=0.5,b=-1.0")
        try:
            q = float(val)
        except ValueError:
            raise TargetError(f"target {part!r}: {val!r} is not a number (rad)") from None
        if not math.isfinite(q):
            raise TargetError(f"target {part!r}: the value must be finite (rad)")
        if name.strip() in out:
            raise TargetError(f"target names joint {name.strip()!r} twice")
        out[name.strip()] = q
    if not out:
        raise TargetError("no target given; write NAME=Q (rad), several as a=0.5,b=-1.0")
    return out


def check_targets(targets: Mapping[str, float], limits: Mapping[str, JointLimits]) -> dict[str, float]:
    """Refuse unknown joints and targets outside the limits, naming the joint, the value and the
    range. Returns the targets as floats."""
    out = {}
    for n, q in targets.items():
        if n not in limits:
            raise TargetError(f"target for joint {n!r}: the rig has no such joint; its joints are {sorted(limits)}")
        lim = limits[n]
        try:
            q = float(q)
        except (TypeError, ValueError):
            raise TargetError(f"target for joint {n!r}: {q!r} is not a number (rad)") from None
        if not (math.isfinite(q) and lim.contains(q)):
            raise TargetError(f"target {n}={q:g} rad is outside the joint's limits [{lim.lo:g}, {lim.hi:g}] rad; "
                              "choose a target inside them (the rig file's min/max, narrowed where a calibration's "
                              "compensation would send the servo past its own limits)")
        out[n] = q
    return out
