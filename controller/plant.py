"""The servo as a plant: what one joint does with a position command.

A position-controlled servo (AX-12A in joint mode, an X-series servo in extended-position mode, or
``rig.sim.SimServo``) seen from the joint, in joint radians:

    q(t) = offset + gain · x(t),   ẋ = clip((u(t − L) − x) / tau, −v_max, v_max)

``u`` the position command (rad), ``tau`` the first-order time constant (s), ``L`` the dead time
(s), ``v_max`` the speed limit (rad/s, joint side). Inside the speed limit it is a first-order lag
with a transport delay, ``gain · e^{−Ls} / (tau·s + 1)``; a large step is a ramp at ``v_max``.

:class:`ServoPlant` holds one joint's parameters, from the rig's nominal defaults or a calibration
(``i2j calibrate``'s ``joints.<name>`` table). It gives

- ``continuous()``: the lag as a python-control transfer function (no delay; python-control has no
  delay element, and a Padé approximant is only ``pade_continuous``'s business);
- ``discrete(dt, extra_delay)``: the *exact* zero-order-hold discretisation of lag plus delay at the
  loop period, the delay split into whole periods (``z^-n``) and a fraction (one extra zero),
  which is what the design checks its margins on;
- ``min_move_time(dq)``: the speed-limited lower bound on a move's duration;
- :class:`NominalServo`: a step-by-step simulation of the nominal plant, the law's reference model.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Mapping

import numpy as np

from controller.servo_response import advance

if TYPE_CHECKING:  # python-control is imported where a transfer function is made (it costs ~1.5 s)
    import control

# AX-12A: about 59 rpm unloaded at 12 V, i.e. 6.2 rad/s at the horn; 1024 steps over 300°.
AX12A_SPEED = 6.2  # rad/s at the servo horn
SERVO_STEP = 0.005113  # rad per tick at the servo horn (300° / 1024)
# Nominal servo speed at the horn per model, rad/s (datasheet no-load figures at 12 V).
MODEL_SPEED = {"ax-12a": AX12A_SPEED, "xl430": 6.4, "xm430": 4.8}


@dataclass(frozen=True)
class ServoPlant:
    """One joint's servo, in joint radians and seconds.

    Attributes:
        name: joint name.
        tau: first-order time constant, s (> 0).
        dead_time: transport delay from command to motion, s (≥ 0).
        gain: joint rad per commanded rad (static; 1 for a perfect gear/spool model).
        offset: joint rad at command 0.
        max_speed: speed limit, joint rad/s (> 0).
        backlash, deadband: rad; not part of the linear model, kept for the feed-forward and docs.
        source: where the figures came from ("nominal", "calibration", ...).
    """

    name: str
    tau: float = 0.05
    dead_time: float = 0.0
    gain: float = 1.0
    offset: float = 0.0
    max_speed: float = AX12A_SPEED
    backlash: float = 0.0
    deadband: float = 0.0
    source: str = "nominal"

    def __post_init__(self) -> None:
        for k in ("tau", "max_speed"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"plant {self.name!r}: {k} = {v!r} must be a finite number > 0")
        for k in ("dead_time", "backlash", "deadband"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"plant {self.name!r}: {k} = {v!r} must be a finite number ≥ 0")
        if not (math.isfinite(self.gain) and abs(self.gain) > 1e-6):
            raise ValueError(f"plant {self.name!r}: gain = {self.gain!r} must be finite and not 0")
        if not math.isfinite(self.offset):
            raise ValueError(f"plant {self.name!r}: offset = {self.offset!r} must be finite")

    # ------------------------------------------------------------------ construction
    @classmethod
    def nominal(cls, joint) -> "ServoPlant":
        """The rig's nominal plant for a ``rig.rigfile.JointConfig``: datasheet speed scaled by the
        joint's gear/spool ratio, the documented default time constant and no dead time, offset or
        gain error. A simulated joint's hidden imperfections (``joint.sim``) are deliberately *not*
        read: the controller must not know them; a calibration finds them."""
        from rig.rigfile import SIM_KEYS

        from rig.rigfile import MODEL_TICKS

        model = getattr(joint, "model", "ax-12a")
        speed = MODEL_SPEED.get(model, AX12A_SPEED)
        # the gear/spool ratio against the model's own encoder step (an X-series tick is 2π/4096)
        native = MODEL_TICKS.get(model, (SERVO_STEP, 0))[0]
        ratio = abs(float(getattr(joint, "rad_per_tick", native))) / native
        return cls(name=joint.name, tau=SIM_KEYS["tau"][0], dead_time=SIM_KEYS["dead_time"][0],
                   max_speed=speed * ratio, source="nominal")

    def calibrated(self, calib: Mapping[str, float] | None) -> "ServoPlant":
        """This plant with the figures of a calibration table (keys of ``i2j calibrate``'s
        ``joints.<name>``: offset, gain, backlash, deadband, tau, dead_time; missing keys keep
        their value). ``None`` returns the plant unchanged."""
        if not calib:
            return self
        known = {"offset", "gain", "backlash", "deadband", "tau", "dead_time", "max_speed"}
        unknown = sorted(set(calib) - known - {"trusted"})
        if unknown:
            raise ValueError(f"calibration of joint {self.name!r} has unknown key(s) {unknown}; known: {sorted(known)}")
        vals = {k: float(calib[k]) for k in known if k in calib and calib[k] is not None}
        return replace(self, **vals, source="calibration")

    # ------------------------------------------------------------------ models
    @property
    def linear_band(self) -> float:
        """|u − x| below which the servo is linear (not speed-limited), rad."""
        return self.tau * self.max_speed

    def continuous(self) -> control.TransferFunction:
        """``gain / (tau·s + 1)``: the lag without its delay (rad per rad)."""
        import control

        s = control.tf("s")
        return self.gain / (self.tau * s + 1)

    def pade_continuous(self, extra_delay: float = 0.0, order: int = 3) -> control.TransferFunction:
        """The lag with its delay (dead time + ``extra_delay``, s) as a Padé approximant: for plots
        and cross-checks; the design uses the exact discrete delay of :meth:`discrete`."""
        import control

        L = self.dead_time + extra_delay
        if L <= 0:
            return self.continuous()
        num, den = control.pade(L, order)
        return self.continuous() * control.tf(num, den)

    def discrete(self, dt: float, extra_delay: float = 0.0) -> control.TransferFunction:
        """Exact ZOH equivalent of ``gain·e^{−Ls}/(tau·s + 1)`` at period ``dt`` (s), with
        ``L = dead_time + extra_delay`` (s; the loop's sensing and computing latency).

        With ``L = n·dt + θ`` (0 ≤ θ < dt) and ``a = e^{−dt/tau}``:
        ``G(z) = gain · (b1·z + b2) / (z^{n+1} (z − a))``, ``b1 = 1 − e^{−(dt−θ)/tau}``,
        ``b2 = e^{−(dt−θ)/tau} − a`` — no approximation of the delay.
        """
        if not dt > 0:
            raise ValueError(f"dt = {dt!r} must be > 0 s")
        L = self.dead_time + max(0.0, extra_delay)
        n = int(math.floor(L / dt + 1e-9))
        theta = max(0.0, L - n * dt)
        a = math.exp(-dt / self.tau)
        e = math.exp(-(dt - theta) / self.tau)
        b1, b2 = 1.0 - e, e - a
        num = [self.gain * b1, self.gain * b2]
        den = np.polymul(np.r_[1.0, np.zeros(n + 1)], [1.0, -a])
        if abs(b2) < 1e-15:  # θ = 0: cancel the common z
            num, den = [self.gain * b1], np.polymul(np.r_[1.0, np.zeros(n)], [1.0, -a])
        import control

        return control.tf(num, list(den), dt)

    def min_move_time(self, dq: float) -> float:
        """The speed-limited minimum duration of a move of ``dq`` rad: ``|dq| / max_speed`` s."""
        return abs(dq) / self.max_speed

    def joint_of_command(self, u: float) -> float:
        """Static map command → joint, rad."""
        return self.offset + self.gain * u

    def command_for(self, q: float) -> float:
        """Inverse static map joint → command, rad (the feed-forward)."""
        return (q - self.offset) / self.gain


class NominalServo:
    """Step-by-step simulation of a :class:`ServoPlant` (speed-limited lag plus dead time), exact
    for a command held over each step. The control law's reference model: what the joint should
    do, nominally, under the commands given.
    """

    def __init__(self, plant: ServoPlant, x0: float = 0.0) -> None:
        self.plant = plant
        self.x = float(x0)  # the servo's own position, command units
        self.t: float | None = None
        self._pending: deque[tuple[float, float]] = deque()  # (time the command takes effect, u)
        self._u = float(x0)

    @property
    def q(self) -> float:
        """The joint position the nominal plant is at, rad."""
        return self.plant.joint_of_command(self.x)

    def reset(self, x0: float, t: float | None = None) -> None:
        self.x = self._u = float(x0)
        self.t = t
        self._pending.clear()

    def command(self, t: float, u: float) -> None:
        """Issue command ``u`` (rad) at time ``t`` (s); it takes effect ``dead_time`` later."""
        self.advance(t)
        self._pending.append((t + self.plant.dead_time, float(u)))

    def pending(self) -> bool:
        """A command issued but not yet acting (within its dead time) whose goal differs from the
        present one."""
        return any(abs(u - self._u) > 1e-9 for _, u in self._pending)

    def shift(self, delta: float) -> None:
        """Move the servo's position, its goal and every pending command by ``delta`` (command
        rad): the same motion under a static map whose command for each joint value moved."""
        self.x += delta
        self._u += delta
        self._pending = deque((t, u + delta) for t, u in self._pending)

    def advance(self, t: float) -> float:
        """Advance to time ``t`` (s); returns the joint position, rad."""
        if self.t is None:
            self.t = t
        while self.t < t - 1e-12:
            t_next = t
            if self._pending and self._pending[0][0] <= self.t + 1e-12:
                self._u = self._pending.popleft()[1]
                continue
            if self._pending and self._pending[0][0] < t:
                t_next = self._pending[0][0]
            self._integrate(t_next - self.t)
            self.t = t_next
        while self._pending and self._pending[0][0] <= self.t + 1e-12:
            self._u = self._pending.popleft()[1]
        return self.q

    def _integrate(self, h: float) -> None:
        # The servo response of the calibration model without its dead band (one closed form).
        p = self.plant
        self.x = advance(self.x, self._u, h, p.tau, p.max_speed, 0.0)
