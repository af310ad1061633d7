"""The servo interface: what the controller drives, real or simulated."""

from __future__ import annotations

from abc import ABC, abstractmethod


class Servo(ABC):
    """One joint's actuator, in joint radians.

    Implementations: ``rig.dynamixel.DynamixelServo`` (the real SDK) and ``rig.sim.SimServo``.
    """

    name: str = "q"

    @abstractmethod
    def command(self, q: float) -> None:
        """Send a position goal, rad (joint space; gear and spool included)."""

    @abstractmethod
    def read(self) -> float | None:
        """Present position from the encoder, rad, or None where there is no trusted encoder."""

    @abstractmethod
    def torque(self, on: bool) -> None:
        """Enable or disable the motor's torque."""

    @abstractmethod
    def close(self) -> None:
        """Release the servo, torque off."""

    def __enter__(self) -> "Servo":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
