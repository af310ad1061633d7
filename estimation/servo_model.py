"""The commanded motion of one joint: the servo's first-order response, as the filter predicts it.

A position servo driven towards a commanded goal ``u`` (rad) moves the joint towards
``q* = offset + gain · u`` (seen ``dead_time`` s after the command) with a first-order response
of time constant ``tau`` (s), its rate capped at ``max_speed`` (rad/s); it does not move while
``|q* − q| ≤ deadband`` (rad). ``backlash`` (rad) is accepted (a calibration file carries it)
but not modelled as a state: it enters the filter's process noise as model error.

:meth:`ServoModel.propagate` integrates that law exactly over a step in which the goal is
constant and returns the new angle with its derivative with respect to the old one (the
filter's linearisation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from estimation.errors import EstimationError

# Defaults: an ideal AX-12A-like joint (matches the rig file's defaults of a simulated joint).
DEFAULTS: dict[str, float] = {
    "tau": 0.05,        # s
    "dead_time": 0.0,   # s
    "max_speed": 6.2,   # rad/s
    "offset": 0.0,      # rad
    "gain": 1.0,        # joint rad per commanded rad
    "backlash": 0.0,    # rad
    "deadband": 0.0,    # rad
}


@dataclass(frozen=True)
class ServoModel:
    """First-order, rate-limited servo response of one joint (rad, s)."""

    tau: float = DEFAULTS["tau"]
    dead_time: float = DEFAULTS["dead_time"]
    max_speed: float = DEFAULTS["max_speed"]
    offset: float = DEFAULTS["offset"]
    gain: float = DEFAULTS["gain"]
    backlash: float = DEFAULTS["backlash"]
    deadband: float = DEFAULTS["deadband"]

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise EstimationError(f"servo model: {f.name} = {v!r} must be a finite number")
        if self.tau <= 0 or self.max_speed <= 0:
            raise EstimationError(
                f"servo model: tau = {self.tau} s and max_speed = {self.max_speed} rad/s must be > 0")
        for k in ("dead_time", "backlash", "deadband"):
            if getattr(self, k) < 0:
                raise EstimationError(f"servo model: {k} = {getattr(self, k)} must be ≥ 0")
        if self.gain == 0:
            raise EstimationError("servo model: gain = 0 would mean commands do not move the joint")

    @classmethod
    def from_dict(cls, d: dict | None, where: str = "servo model") -> "ServoModel":
        """Build from a plain dict of the keys of ``DEFAULTS`` (missing keys take defaults).

        Unknown keys are errors: a misspelt ``tua`` must not silently become the default.
        """
        if d is None:
            return cls()
        if isinstance(d, ServoModel):
            return d
        unknown = sorted(set(d) - set(DEFAULTS))
        if unknown:
            raise EstimationError(
                f"{where}: unknown parameter(s) {unknown}; known are {sorted(DEFAULTS)}")
        try:
            return cls(**{k: float(v) for k, v in d.items()})
        except (TypeError, ValueError) as e:
            if isinstance(e, EstimationError):
                raise EstimationError(f"{where}: {e}") from None
            raise EstimationError(f"{where}: parameters must be numbers ({e})") from None

    def target(self, u: float) -> float:
        """Joint angle (rad) the servo drives to under the commanded goal ``u`` (rad)."""
        return self.offset + self.gain * u

    def propagate(self, q: float, target: float, dt: float) -> tuple[float, float]:
        """Angle after ``dt`` s under a constant ``target`` (rad), and ∂q_new/∂q.

        Exact for the rate-limited first-order law: a saturated phase at ``max_speed`` until
        ``|target − q| = max_speed · tau``, then an exponential approach. Inside the dead band
        the angle does not change and the factor is ``exp(−dt/tau)`` (the servo holds).
        """
        e = target - q
        ae = abs(e)
        db = self.deadband
        if ae <= db:
            # Inside the dead band the motor does not move, but it holds: the joint stays within
            # the band rather than drifting (the returned factor is the holding servo's, not 1,
            # so the filter's uncertainty stays anchored at rest).
            return q, math.exp(-dt / self.tau)
        s = 1.0 if e > 0 else -1.0
        goal = target - s * db
        ae -= db
        tau = self.tau
        vmax = self.max_speed
        knee = vmax * tau
        if ae > knee:
            t_sat = (ae - knee) / vmax
            if t_sat >= dt:
                return q + s * vmax * dt, 1.0
            E = math.exp(-(dt - t_sat) / tau)
            return goal - s * knee * E, E
        E = math.exp(-dt / tau)
        return goal - s * ae * E, E

    def rate(self, q: float, target: float) -> tuple[float, float]:
        """Instantaneous model rate (rad/s) at angle ``q`` and its derivative ∂rate/∂q (1/s)."""
        e = target - q
        ae = abs(e)
        if ae <= self.deadband:
            return 0.0, 0.0
        s = 1.0 if e > 0 else -1.0
        v = (ae - self.deadband) / self.tau
        if v >= self.max_speed:
            return s * self.max_speed, 0.0
        return s * v, -1.0 / self.tau
