"""The discrete control law: feed-forward of the target plus a PI(D) correction on model mismatch.

The servo is position-controlled: it already drives itself to a goal, at its speed limit, within
its own lag. What the camera adds is the truth about where the *joint* is (offset, gain, slack,
dead band between servo and joint), late by the camera's latency. So the command is built in two
degrees of freedom:

    u = ff(r) + C(z)·e,    e = r_m(t_est) − q̂(t_est)

- ``ff(r)``: the feed-forward, the command the plant model says puts the joint at the target ``r``
  (the static inverse ``(r − offset)/gain``, or a calibration's compensation). With a perfect model
  the loop does nothing at all and every move is the servo's own minimum-time move.
- ``r_m``: a reference model, the nominal plant (``plant.NominalServo``: speed-limited lag and dead
  time) driven by the feed-forward: where the joint *should* be now. Feeding back ``r_m − q̂``
  rather than ``r − q̂`` keeps the feedback silent during a speed-limited slew (the error a servo
  moving at full speed shows is not an error the controller can do anything about), so the loop
  does not wind up or overshoot on large moves; it acts on the mismatch only. ``r_m`` is taken at
  the time the estimate refers to (``t_est``), so a late estimate is compared with the model at
  the same instant — this is what keeps the sensor delay from turning into oscillation.
- ``C(z)``: the PI(D) of ``controller.design`` (gains with margins checked after discretisation).

Then the command is saturated to the joint limits (mapped through the model to command space),
and rate-limited. Anti-windup by **clamping** (conditional integration): the integrator does not
integrate while the command is saturated or rate-limited in the direction the error pushes, nor
while the reference model is still slewing (``|r − r_m|`` beyond the servo's linear band).
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Callable, Mapping

from controller.blind import FEEDBACK_SIGMA
from controller.design import Design, pid_discrete_parts
from controller.design_cache import cached_design_pid
from controller.plant import NominalServo, ServoPlant

# Feed-forward: (joint target rad, previous command rad) -> command rad.
FeedForward = Callable[[float, float], float]


@dataclass
class LawState:
    """What one joint's law did in its last step (rad; for telemetry and tests)."""

    target: float = math.nan
    ff: float = math.nan
    ref: float = math.nan
    error: float = 0.0
    integral: float = 0.0
    derivative: float = 0.0
    unsaturated: float = math.nan
    command: float = math.nan
    saturated: bool = False
    rate_limited: bool = False
    integrating: bool = False


class JointLaw:
    """One joint's discrete controller (see the module docstring).

    Args:
        plant: the joint's plant (nominal or calibrated): feed-forward and reference model.
        design: the gains (``controller.design.Design``; its ``dt`` is the nominal period).
        q_min, q_max: joint limits, rad; the command never asks for a joint beyond them.
        rate_limit: largest command speed, rad/s (default 1.5 × the servo's speed limit: never
            slower than the servo, but a wild command cannot jump).
        integrate_band: |r − r_m| (rad) over which the feedback fades in as the reference model
            arrives (none beyond it; integration only in its inner half). Default: twice the
            servo's linear band ``tau · max_speed``, at least 0.1 rad.
        sigma_max: an estimate less certain than this (rad) is not fed back (default
            ``controller.blind.FEEDBACK_SIGMA``, 0.1).
        feedforward: optional ``ff(r, u_prev) -> u`` replacing the static inverse (for a
            calibration's compensation of backlash and dead band).
    """

    def __init__(self, plant: ServoPlant, design: Design, q_min: float, q_max: float, *,
                 rate_limit: float | None = None, integrate_band: float | None = None,
                 feedforward: FeedForward | None = None, sigma_max: float = FEEDBACK_SIGMA) -> None:
        if not q_min < q_max:
            raise ValueError(f"joint {plant.name!r}: limits {q_min} .. {q_max} rad are empty")
        self.plant, self.design = plant, design
        self.q_min, self.q_max = float(q_min), float(q_max)
        c1, c2 = plant.command_for(q_min), plant.command_for(q_max)
        self.u_min, self.u_max = min(c1, c2), max(c1, c2)
        self.rate_limit = float(rate_limit) if rate_limit else 1.5 * plant.max_speed
        self.integrate_band = float(integrate_band) if integrate_band else max(0.1, 2 * plant.linear_band)
        self.sigma_max = float(sigma_max)
        self._ff = feedforward
        self.ref = NominalServo(plant)
        self._ref_hist: deque[tuple[float, float]] = deque(maxlen=64)
        self.x_i = 0.0  # integrator state, rad (command units)
        self.x_d = 0.0  # derivative filter state
        self._a_d = self._b_d = self._c_d = self._d_d = 0.0
        if design.kd:
            self._a_d, self._b_d, self._c_d, self._d_d = pid_discrete_parts(
                design.kp, design.ki, design.kd, design.tf, design.dt)["d"]
        self.u_prev: float | None = None
        self.u_ff_prev: float | None = None
        self.t_prev: float | None = None
        self.state = LawState()
        self._rest_since: float | None = None
        # The servo has settled once the reference model has rested this long (s).
        self.settle_time = plant.dead_time + 4 * plant.tau + 2 * design.loop_delay

    @property
    def name(self) -> str:
        return self.plant.name

    def reset(self, t: float, q: float, u: float | None = None) -> None:
        """Start from the joint at ``q`` (rad) at time ``t`` (s), the servo holding command ``u``
        (default: the model's command for ``q``). Clears the integrator."""
        u0 = self.plant.command_for(q) if u is None else float(u)
        self.ref.reset(u0, t)
        self._ref_hist.clear()
        self._ref_hist.append((t, self.ref.q))
        self.x_i = self.x_d = 0.0
        self.u_prev = self.u_ff_prev = u0
        self.t_prev = t
        self.state = LawState(command=u0)

    def resting(self, t: float) -> bool:
        """True once the reference model has been at rest on the feed-forward goal for
        ``settle_time`` s (four lags: conservative; the loop's online map and its anchor take
        frames from ``static_time`` on, see ``rest_age``)."""
        return self._rest_since is not None and t - self._rest_since >= self.settle_time

    def rest_age(self, t: float) -> float:
        """Seconds the reference model has rested on the feed-forward goal at time ``t`` (−inf
        while it moves)."""
        return t - self._rest_since if self._rest_since is not None else -math.inf

    @property
    def static_time(self) -> float:
        """Seconds after the reference model arrives by which the joint itself is still and its
        image has reached the loop: dead time, one lag and the loop's delay (in ``i2j bench loop``
        two lags and two frames placed the blind targets no better, and later)."""
        return self.plant.dead_time + self.plant.tau + self.design.loop_delay

    def set_map(self, offset: float, gain: float) -> None:
        """Replace the plant's static map (``q = offset + gain·u``) while at rest, without
        changing the command: the feed-forward's change moves out of the integrator, and the
        reference model is shifted to the new goal."""
        tgt = self.state.target
        if not math.isfinite(tgt):
            return
        old = self.plant.command_for(tgt)
        self.plant = replace(self.plant, offset=float(offset), gain=float(gain), source=self.plant.source + "+online")
        new = self.plant.command_for(tgt)
        delta = new - old
        self.ref.plant = self.plant
        self.ref.shift(delta)
        self.u_ff_prev += delta
        self.x_i -= delta
        c1, c2 = self.plant.command_for(self.q_min), self.plant.command_for(self.q_max)
        self.u_min, self.u_max = min(c1, c2), max(c1, c2)

    def _ref_at(self, t: float) -> float:
        h = self._ref_hist
        if not h or t >= h[-1][0]:
            return self.ref.q
        i = bisect_left([x[0] for x in h], t)
        if i == 0:
            return h[0][1]
        (t0, q0), (t1, q1) = h[i - 1], h[i]
        return q0 + (q1 - q0) * (t - t0) / (t1 - t0) if t1 > t0 else q1

    def feedforward(self, r: float) -> float:
        u_prev = self.u_prev if self.u_prev is not None else self.plant.command_for(r)
        return self._ff(r, u_prev) if self._ff else self.plant.command_for(r)

    def step(self, t: float, target: float, q_est: float | None, t_est: float | None = None,
             sigma: float | None = None) -> float:
        """One control step at time ``t`` (s): returns the command (rad).

        ``q_est`` (rad) is the joint estimate, valid at ``t_est`` (s; default ``t``), with its σ
        (rad, optional). ``None`` (no estimate), or a σ above ``sigma_max`` (the camera cannot tell
        the joint: tendon slack, occlusion), holds the feedback — no proportional action, no
        integration — and the feed-forward and the integrator's content carry the joint.
        """
        if self.t_prev is None:
            self.reset(t, q_est if q_est is not None else target)
        h = max(1e-6, t - self.t_prev) if self.t_prev is not None and t > self.t_prev else self.design.dt
        d = self.design
        u_ff_goal = min(max(self.feedforward(target), self.u_min), self.u_max)
        # The feed-forward goes through the same rate limit as the command, so the reference model
        # sees the command the servo will really get.
        step_max = self.rate_limit * h
        u_ff = self.u_ff_prev + min(max(u_ff_goal - self.u_ff_prev, -step_max), step_max)
        self.ref.command(t, u_ff)  # issued now; acts after the model's dead time
        self._ref_hist.append((t, self.ref.advance(t)))
        ref_now = self.ref.q
        r_m = self._ref_at(t if t_est is None else t_est)
        trusted = q_est is not None and math.isfinite(q_est) and (sigma is None or sigma <= self.sigma_max)
        e = r_m - float(q_est) if trusted else 0.0
        # Feedback fades in as the reference model arrives: while the servo slews at its speed
        # limit, an error (mostly the estimate's lag) is nothing the feedback could fix, and
        # acting on it would only push the goal past the target.
        gap = abs(target - ref_now)
        w = min(1.0, max(0.0, 2.0 - 2.0 * gap / self.integrate_band))
        e_fb = w * e
        # Derivative part (discrete first-order filter of c2d(Kd s/(Tf s+1))).
        u_d = self._c_d * self.x_d + self._d_d * e_fb if d.kd else 0.0
        u_unsat = u_ff + d.kp * e_fb + self.x_i + u_d
        u_sat = min(max(u_unsat, self.u_min), self.u_max)
        saturated = u_sat != u_unsat
        du = u_sat - self.u_prev
        u = self.u_prev + min(max(du, -step_max), step_max)
        rate_limited = abs(u - u_sat) > 1e-12
        # Clamping: integrate only if it does not push further into a limit, and only once the
        # reference has (nearly) arrived — the servo's speed limit is a saturation too.
        pushing = (u - u_unsat) * e < 0 if (saturated or rate_limited) else False
        slewing = gap > 0.5 * self.integrate_band
        integrating = trusted and not pushing and not slewing
        if integrating:
            self.x_i += d.ki * h * e
        if d.kd:
            self.x_d = self._a_d * self.x_d + self._b_d * e_fb
        at_rest = u_ff == u_ff_goal and abs(u_ff_goal - self.ref.x) < 5e-3 and not self.ref.pending()
        if not at_rest:
            self._rest_since = None
        elif self._rest_since is None:
            self._rest_since = t
        self.u_prev, self.u_ff_prev, self.t_prev = u, u_ff, t
        self.state = LawState(target=float(target), ff=u_ff, ref=r_m, error=e, integral=self.x_i, derivative=u_d,
                              unsaturated=u_unsat, command=u, saturated=saturated, rate_limited=rate_limited,
                              integrating=integrating)
        return u


@dataclass
class ControlLaw:
    """The law of every joint: ``step(t, targets, q_est, t_est) -> commands`` (dicts by joint name,
    rad); ``dt`` (s) is the sample time its gains were designed at, the loop's frame period."""

    joints: dict[str, JointLaw] = field(default_factory=dict)
    dt: float = 1 / 30

    @classmethod
    def build(cls, plants: Mapping[str, ServoPlant], limits: Mapping[str, tuple[float, float]], *,
              dt: float = 1 / 30, loop_delay: float = 0.05, gains: Mapping[str, Mapping[str, float]] | None = None,
              feedforward: Mapping[str, FeedForward] | None = None, **law_kw) -> "ControlLaw":
        """Design each joint's gains (``design_pid``, through ``design_cache``: a plant designed at an
        earlier start is read back; or check the given ``gains[joint]`` = {kp, ki[, kd, tf]}) and
        build its law. Refuses a design below the margin bounds."""
        laws = {}
        for name, plant in plants.items():
            g = dict((gains or {}).get(name, {}))
            design = cached_design_pid(plant, dt, loop_delay, **g)
            lo, hi = limits[name]
            laws[name] = JointLaw(plant, design, lo, hi, feedforward=(feedforward or {}).get(name), **law_kw)
        return cls(laws, float(dt))

    @property
    def names(self) -> list[str]:
        return list(self.joints)

    def designs(self) -> dict[str, dict]:
        return {n: law.design.summary() for n, law in self.joints.items()}

    def reset(self, t: float, q: Mapping[str, float], u: Mapping[str, float] | None = None) -> None:
        for n, law in self.joints.items():
            law.reset(t, q[n], None if u is None else u.get(n))

    def step(self, t: float, targets: Mapping[str, float], q_est: Mapping[str, float] | None,
             t_est: float | None = None, sigma: Mapping[str, float] | None = None) -> dict[str, float]:
        return {n: law.step(t, targets[n], None if q_est is None else q_est.get(n), t_est,
                            None if sigma is None else sigma.get(n))
                for n, law in self.joints.items()}

    def states(self) -> dict[str, LawState]:
        return {n: law.state for n, law in self.joints.items()}
