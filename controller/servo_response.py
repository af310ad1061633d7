"""The grey-box response of a position servo driving a joint through a slack tendon.

This is the model that sensorless calibration fits (``controller.calibrate``) and whose inverse
the command compensation applies (``controller.calibration``). From the command ``u`` (rad) to the
joint ``q`` (rad)::

    u ──► dead time T ──► servo p (first order τ, speed limit v, dead band d) ──► slack (play b) ──► q = offset + gain · x

- Dead time ``T`` (s): the servo acts on ``u(t − T)``.
- Servo ``p`` (rad): moves toward its goal ``g`` with ``dp/dt = (g − p)/τ``, at most ``v`` rad/s, and
  only while ``|g − p| > d``: inside the dead band (a Dynamixel's compliance margin) it rests, so a
  move ends ``d`` short of the goal, on the side it came from.
- Slack: the tendon transmits ``p`` through a play of total width ``b`` (rad): ``x`` stays put until
  ``p`` is ``b/2`` away, then is dragged along (``x = clamp(x, p − b/2, p + b/2)``).
- Static map: ``q = offset + gain · x``.

So a slow sweep up settles at ``q = offset + gain (u − d − b/2)`` and a sweep down at
``offset + gain (u + d + b/2)``: dead band and slack both open a hysteresis of width
``gain (2 d + b)``. They differ in time: after a reversal the servo moves through the slack
(the joint starts late, by ``b / v`` at full speed) while inside a dead band nothing moves.

The response is computed exactly, segment by segment between command changes (exponential and
linear pieces in closed form), so a fit can afford hundreds of evaluations of a record of a
thousand frames.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

#: Parameter names in the order of :meth:`ServoResponse.vector`.
PARAMS = ("offset", "gain", "backlash", "deadband", "tau", "dead_time", "max_speed")


@dataclass
class ServoResponse:
    """Parameters of the command → joint response (rad, s; ``gain`` joint rad per commanded rad)."""

    offset: float = 0.0
    gain: float = 1.0
    backlash: float = 0.0
    deadband: float = 0.0
    tau: float = 0.05
    dead_time: float = 0.0
    max_speed: float = 6.2

    def vector(self) -> np.ndarray:
        return np.array([getattr(self, k) for k in PARAMS], dtype=float)

    @classmethod
    def from_vector(cls, v) -> "ServoResponse":
        return cls(**{k: float(x) for k, x in zip(PARAMS, v)})

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = float(getattr(self, f.name))
            if not math.isfinite(v):
                raise ValueError(f"servo response {f.name} = {v} must be finite")
            setattr(self, f.name, v)
        if self.tau <= 0 or self.max_speed <= 0:
            raise ValueError(f"servo response needs tau > 0 and max_speed > 0, got tau={self.tau}, max_speed={self.max_speed}")


def advance(p: float, goal: float, dt: float, tau: float, vmax: float, db: float) -> float:
    """Servo position (rad) after ``dt`` s toward ``goal`` from ``p`` (closed form): speed-limited
    first order, resting inside the dead band ``db`` (``db = 0``: the plain lag of
    ``controller.plant.NominalServo``)."""
    e = goal - p
    E = abs(e)
    if E <= db or dt <= 0:
        return p
    s = 1.0 if e > 0 else -1.0
    knee = vmax * tau  # above this error the speed limit binds
    if E > knee:
        t_lin = (E - max(knee, db)) / vmax
        if dt <= t_lin:
            return p + s * vmax * dt
        if knee <= db:  # reaches the dead band while still speed limited
            return goal - s * db
        dt -= t_lin
        E = knee
    # exponential: |e|(t) = E exp(-t/τ), until it reaches the dead band
    if db > 0:
        t_stop = tau * math.log(E / db)
        if dt >= t_stop:
            return goal - s * db
    return goal - s * E * math.exp(-dt / tau)


def simulate(params: ServoResponse, t_cmd, u_cmd, t_eval, *, p0: float | None = None,
             x0: float | None = None, substep: float = 0.004) -> np.ndarray:
    """Joint values (rad) at the times ``t_eval`` (s) for a piecewise-constant command.

    Args:
        t_cmd: ``[K]`` s, increasing: the times the command changed.
        u_cmd: ``[K]`` rad: the command from each of those times on.
        t_eval: ``[N]`` s, increasing: where to evaluate the joint.
        p0, x0: servo position and slack position before the first command (default: at rest at
            ``u_cmd[0]``, slack centred).
        substep: s; the play operator is exact on monotone servo motion, which each segment is,
            so this only bounds the step between evaluations inside long segments.

    Returns ``[N]`` joint values, rad.
    """
    t_cmd = np.asarray(t_cmd, float)
    u_cmd = np.asarray(u_cmd, float)
    t_eval = np.asarray(t_eval, float)
    if t_cmd.shape != u_cmd.shape or t_cmd.ndim != 1 or len(t_cmd) == 0:
        raise ValueError("t_cmd and u_cmd must be equal-length 1-D arrays with at least one command")
    tau, vmax = params.tau, params.max_speed
    db, h = max(params.deadband, 0.0), max(params.backlash, 0.0) / 2
    p = float(u_cmd[0]) if p0 is None else float(p0)
    x = p if x0 is None else float(x0)
    tc = (t_cmd + params.dead_time).tolist()
    uc = u_cmd.tolist()
    out = np.empty(len(t_eval))
    k = -1  # index of the active command (the last with tc <= t); before the first, the servo rests
    t = min(tc[0], float(t_eval[0])) if len(t_eval) else tc[0]
    goal = p
    off, g = params.offset, params.gain
    for i, te in enumerate(t_eval.tolist()):
        while True:
            nxt = tc[k + 1] if k + 1 < len(tc) else math.inf
            t_to = min(te, nxt)
            if t_to > t:
                p_new = advance(p, goal, t_to - t, tau, vmax, db)
                # p moves monotonically inside one goal segment: the play is exact at its end
                if p_new - x > h:
                    x = p_new - h
                elif x - p_new > h:
                    x = p_new + h
                p, t = p_new, t_to
            if nxt <= te:
                k += 1
                goal = uc[k]
                continue
            break
        out[i] = off + g * x
    return out


def static_map(params: ServoResponse, u, direction) -> np.ndarray:
    """Settled joint (rad) after approaching command ``u`` from below (direction +1) or above (−1)."""
    u = np.asarray(u, float)
    d = np.sign(direction)
    return params.offset + params.gain * (u - d * (params.deadband + params.backlash / 2))
