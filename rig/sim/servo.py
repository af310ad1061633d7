"""A simulated position servo (an AX-12A in joint mode) with the imperfections calibration must find.

Model (joint radians and seconds throughout; keys are the rig file's ``SIM_KEYS``):

* **Quantisation.** A command ``u`` becomes a goal of whole ticks, g = rad_per_tick · round(u /
  rad_per_tick); the encoder reports the motor position m the same way.
* **Dead time.** A command takes effect ``dead_time`` s after it was sent.
* **Motion.** dm/dt = clip((g − m) / tau, −max_speed, +max_speed): a first-order lag with time
  constant ``tau`` behind a speed limit ``max_speed`` (the AX-12A: about 6.2 rad/s unloaded).
  It is integrated exactly (a ramp while |g − m| > tau · max_speed, then an exponential).
* **Dead band.** The motor stops as soon as |g − m| ≤ ``deadband`` (the AX-12A's compliance
  margin), so a command closer than that to where it stands does not move it at all.
* **Backlash** (play between spool and joint, tendon slack on reversal): the joint side j follows
  m only when m pushes it, j ← clip(j, m − backlash/2, m + backlash/2).
* **Offset and gain.** The true joint value is ``q_true = offset + gain · j``. The encoder sees m,
  not q_true: ``read()`` returns the quantised m, ``true_q`` the hidden truth.
* **Faults.** ``drop``: the probability that a reply is lost on one try; each transaction makes
  ``retries`` tries (a lost reply to a goal still moved the servo: the instruction got there) and
  raises :class:`rig.errors.ServoError` when every try was lost. :meth:`stall` freezes the motor
  (an overload) for a while; commands are still taken, motion resumes after it.
* **Limits.** A command outside [min, max] is refused with :class:`~rig.errors.ServoError`, as the
  AX-12A refuses goals beyond its angle limits. Torque off stops the motor where it is; a new goal
  turns torque on again (as writing the AX-12A's goal register does).

The state advances lazily: every call first brings the servo to ``clock.now()``.
"""

from __future__ import annotations

import math
import zlib
from collections import deque

import numpy as np

from rig.errors import ServoError
from rig.rigfile import JointConfig
from rig.servo import Servo
from rig.sim.clock import SimClock


class SimServo(Servo):
    """A simulated servo for ``joint`` on ``clock``.

    Args:
        joint: the joint's configuration (limits, ``rad_per_tick``, hidden ``sim`` imperfections).
        clock: the simulated rig's clock.
        seed: seeds the fault injection (dropped replies).
        encoder: False for a servo without a trusted encoder (``read()`` returns None).
        drop: probability that one reply is lost (0 ≤ drop < 1); default: the rig file's ``drop`` key.
        retries: tries per transaction before a lost reply becomes a ServoError.
        initial: starting joint position of the motor, rad (default: the middle of the limits).
    """

    def __init__(self, joint: JointConfig, clock: SimClock, seed: int = 0, *, encoder: bool = True,
                 drop: float | None = None, retries: int = 3, initial: float | None = None) -> None:
        drop = joint.sim_value("drop") if drop is None else drop
        if not 0.0 <= drop < 1.0:
            raise ServoError(f"joint {joint.name!r}: drop = {drop} must be in [0, 1)")
        if retries < 1:
            raise ServoError(f"joint {joint.name!r}: retries = {retries} must be at least 1")
        self.joint = joint
        self.name = joint.name
        self.clock = clock
        self.encoder = bool(encoder)
        self.drop = float(drop)
        self.retries = int(retries)
        v = joint.sim_value
        self.offset, self.gain, self.backlash = v("offset"), v("gain"), v("backlash")
        self.deadband, self.tau, self.max_speed, self.dead_time = v("deadband"), v("tau"), v("max_speed"), v("dead_time")
        self.step = abs(joint.rad_per_tick)
        self._rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(joint.name.encode())])
        m0 = 0.5 * (joint.min + joint.max) if initial is None else float(initial)
        self._m = self._quantise(m0)
        self._g = self._m
        self._j = self._m
        self._t = clock.now()
        self._pending: deque[tuple[float, float]] = deque()
        self._stalls: list[tuple[float, float]] = []
        self._torque = True
        self._closed = False
        self.stats = {"tries": 0, "dropped": 0, "failed": 0, "commands": 0}

    # -- the model -----------------------------------------------------------------------------
    def _quantise(self, x: float) -> float:
        return self.step * round(x / self.step)

    def _advance(self, t: float) -> None:
        while self._pending and self._pending[0][0] <= t:
            te, g = self._pending.popleft()
            self._move_to(te)
            self._g = g
        self._move_to(t)

    def _move_to(self, t1: float) -> None:
        """Integrate the motion from ``self._t`` to ``t1`` exactly, honouring stalls."""
        while self._t < t1:
            t0 = self._t
            end, frozen = t1, not self._torque
            for s0, s1 in self._stalls:
                if s0 <= t0 < s1:
                    frozen, end = True, min(t1, s1)
                    break
                if t0 < s0 < end:
                    end = s0
            if not frozen:
                self._m = self._lag(self._m, self._g, end - t0)
                lo, hi = self._m - self.backlash / 2, self._m + self.backlash / 2
                self._j = min(max(self._j, lo), hi)
            self._t = end

    def _lag(self, m: float, g: float, dt: float) -> float:
        """Motor position after ``dt`` s of rate-limited first-order motion toward ``g``, stopping at the dead band."""
        e = g - m
        sgn = 1.0 if e > 0 else -1.0
        a = abs(e)
        stop = self.deadband
        if a <= stop or dt <= 0:
            return m
        knee = self.tau * self.max_speed          # |e| below which the lag, not the speed limit, rules
        if a > knee:
            t_ramp = (a - max(knee, stop)) / self.max_speed
            if dt <= t_ramp:
                return m + sgn * self.max_speed * dt
            dt -= t_ramp
            a = max(knee, stop)
            if a <= stop:
                return g - sgn * stop
        a_new = a * math.exp(-dt / self.tau)
        if a_new <= stop:
            a_new = stop
        return g - sgn * a_new

    # -- faults --------------------------------------------------------------------------------
    def _transaction(self, what: str) -> None:
        for k in range(self.retries):
            self.stats["tries"] += 1
            if self.drop and self._rng.random() < self.drop:
                self.stats["dropped"] += 1
                continue
            return
        self.stats["failed"] += 1
        raise ServoError(f"joint {self.name!r} (simulated servo id {self.joint.id}): no status reply to {what} "
                         f"after {self.retries} tries (injected fault drop = {self.drop})")

    def stall(self, duration: float, start: float | None = None) -> None:
        """Freeze the motor from ``start`` (s, default now) for ``duration`` s, as an overload would."""
        t0 = self.clock.now() if start is None else float(start)
        self._stalls.append((t0, t0 + float(duration)))
        self._stalls.sort()

    def stalled(self) -> bool:
        t = self.clock.now()
        return any(s0 <= t < s1 for s0, s1 in self._stalls)

    # -- Servo ---------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise ServoError(f"joint {self.name!r}: the simulated servo is closed")

    def command(self, q: float) -> None:
        """Goal position, rad; takes effect after ``dead_time``. Raises ServoError beyond the limits."""
        self._check_open()
        q = float(q)
        if not math.isfinite(q):
            raise ServoError(f"joint {self.name!r}: goal {q} is not a finite number")
        if not self.joint.min <= q <= self.joint.max:
            raise ServoError(f"joint {self.name!r}: goal {q:.4f} rad is outside its limits "
                             f"[{self.joint.min}, {self.joint.max}] rad (angle limit error); clamp it first")
        now = self.clock.now()
        self._advance(now)
        if not self._torque:  # writing a goal turns torque on, as on the AX-12A
            self._torque = True
        self._pending.append((now + self.dead_time, self._quantise(q)))
        self.stats["commands"] += 1
        self._transaction("goal position")

    def read(self) -> float | None:
        """Encoder position, rad (quantised to ``rad_per_tick``), or None without an encoder."""
        self._check_open()
        self._advance(self.clock.now())
        if not self.encoder:
            return None
        self._transaction("present position")
        return self._quantise(self._m)

    def read_state(self) -> dict[str, float | None]:
        """``{"q": encoder rad (None without encoder), "q_dot": rad/s, "load": 1.0 while stalled, else 0.0}``."""
        self._check_open()
        now = self.clock.now()
        self._advance(now)
        self._transaction("present position, speed and load")
        stalled = any(s0 <= now < s1 for s0, s1 in self._stalls)
        e = self._g - self._m
        if stalled or not self._torque or abs(e) <= self.deadband:
            v = 0.0
        elif abs(e) > self.tau * self.max_speed:
            v = math.copysign(self.max_speed, e)
        else:
            v = e / self.tau
        return {"q": self._quantise(self._m) if self.encoder else None, "q_dot": v, "load": 1.0 if stalled else 0.0}

    def torque(self, on: bool) -> None:
        """Torque off: the motor stops where it is. Torque on: it holds where it stands (a new goal
        also turns torque on)."""
        self._check_open()
        self._advance(self.clock.now())
        if on and not self._torque:
            self._pending.clear()
            self._g = self._m
        self._torque = bool(on)

    def close(self) -> None:
        if not self._closed:
            self._advance(self.clock.now())
            self._torque = False
            self._closed = True

    # -- the hidden truth ----------------------------------------------------------------------
    @property
    def true_q(self) -> float:
        """The joint's true value, rad (what the camera sees; hidden from a real rig)."""
        self._advance(self.clock.now())
        return self.offset + self.gain * self._j

    @property
    def position(self) -> float:
        """The motor position m, rad, unquantised (what the encoder would read with infinite resolution)."""
        self._advance(self.clock.now())
        return self._m

    @property
    def goal(self) -> float:
        """The goal in force now (quantised), rad."""
        self._advance(self.clock.now())
        return self._g
