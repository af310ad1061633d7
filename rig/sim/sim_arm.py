"""The simulated arm as a whole: one :class:`~rig.sim.servo.SimServo` per joint, and its true shape."""

from __future__ import annotations

from rig.rigfile import RigConfig
from rig.sim.arm import ArmParams, DEFAULT_Q
from rig.sim.clock import SimClock
from rig.sim.servo import SimServo


class SimArm:
    """The servos of a simulated rig's joints on one clock.

    Args:
        cfg: the rig (every joint ``servo = "sim"``).
        clock: the rig's clock.
        seed: seeds each servo's fault injection.
        params: arm geometry for the camera (default :class:`~rig.sim.arm.ArmParams`).
        servo_kw: extra keyword arguments for every :class:`SimServo` (``drop``, ``encoder``, ...).

    ``state()`` is the camera's ``arm_state``: the true joint values now, rad. The motors start at
    ``rig.sim.arm.DEFAULT_Q`` (a at its fourth set-point, 10.74 rad; b at 0) where that lies inside
    the limits, else in the middle of them.
    """

    def __init__(self, cfg: RigConfig, clock: SimClock, seed: int = 0, params: ArmParams | None = None,
                 **servo_kw) -> None:
        self.cfg, self.clock, self.params = cfg, clock, params or ArmParams()
        self.servos: dict[str, SimServo] = {}
        for j in cfg.joints:
            initial = None
            if j.name in DEFAULT_Q and j.min <= DEFAULT_Q[j.name] <= j.max:
                initial = DEFAULT_Q[j.name]
            self.servos[j.name] = SimServo(j, clock, seed=seed, initial=initial, **servo_kw)

    def state(self) -> dict[str, float]:
        """True joint values now, ``{name: rad}``."""
        return {name: s.true_q for name, s in self.servos.items()}

    def close(self) -> None:
        for s in self.servos.values():
            s.close()
