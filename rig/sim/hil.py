"""Hardware in the loop: simulated joints behind the Dynamixel emulator, for the real driver.

A joint with ``servo = "emulated"`` is a :class:`rig.sim.SimServo` (its ``sim`` keys are the hidden
imperfections) inside an :class:`~rig.sim.dynamixel_emulator.EmulatedServo` of the joint's
``model``, on a pseudo-terminal; the rig drives it through ``rig.dynamixel.DynamixelServo`` and the
real dynamixel-sdk, on the wall clock. Joints of one protocol share one emulated bus (one port);
AX-12A joints (Protocol 1.0) and X-series joints (Protocol 2.0) get one each.

The built-in ``--rig hil`` (:func:`hil_rig`): the simulated rig's two joints, their limits and
hidden imperfections, behind

    joint  model    protocol  rad_per_tick         zero_tick  ticks over the limits
    a      AX-12A   1.0       0.005113 (300°/1024)  -1502     336 .. 688 (of 0..1023, joint mode)
    b      XM430    2.0       2π/4096               2048      -1368 .. 5464 (extended position)

b's range, ±5.24 rad, does not fit an AX-12A: its 1024 ticks cover 300° (±2.62 rad) at its own
step, and a 2:1 spool would still fall 0.4 ticks short at each end (±5.236 rad) while doubling the
step to 0.0102 rad; so b is an XM430 in extended-position mode (multi-turn). b's hidden speed is
an XM430's no-load 4.8 rad/s (46 rpm at 12 V); its other imperfections are the simulated rig's.
"""

from __future__ import annotations

import copy
import dataclasses
import time

from rig.rigfile import MODEL_TICKS, CameraConfig, JointConfig, RigConfig

# each joint's servo: its model's tick (MODEL_TICKS), a's zero moved so that its limits fit 0..1023
HIL_SERVOS = {"a": {"model": "ax-12a", "id": 1, "rad_per_tick": MODEL_TICKS["ax-12a"][0], "zero_tick": -1502},
              "b": {"model": "xm430", "id": 2, "rad_per_tick": MODEL_TICKS["xm430"][0],
                    "zero_tick": MODEL_TICKS["xm430"][1]}}


def hil_rig() -> RigConfig:
    """The built-in hardware-in-the-loop rig (``--rig hil``): see the module docstring."""
    from rig.sim.default import DEFAULT_IMPERFECTIONS, LIMITS

    joints = []
    for name in ("a", "b"):
        sim = copy.deepcopy(DEFAULT_IMPERFECTIONS[name])
        if HIL_SERVOS[name]["model"] == "xm430":
            sim["max_speed"] = 4.8
        joints.append(JointConfig(name=name, servo="emulated", min=LIMITS[name][0], max=LIMITS[name][1], sim=sim,
                                  **HIL_SERVOS[name]))
    return RigConfig(camera=CameraConfig(source="sim", width=480, height=330, fps=30.0), joints=joints, path="hil")


class EmulatedJoints:
    """The emulated buses of a rig's ``servo = "emulated"`` joints.

    Attributes:
        emulators: ``{protocol: DynamixelEmulator}`` (one pseudo-terminal each).
        configs: the joints rewritten as ``servo = "dynamixel"`` on their bus's port, for
            ``DynamixelServo.from_configs``.
        physics: ``{joint: SimServoPhysics}``; ``truth()`` gives the true joint values (rad).
        ids: ``{joint: (emulator, servo id)}``, where a fault is injected.
        answerers: ``{port: emulator.answer}``, for ``DynamixelServo.from_configs``: the driver
            writes through it and the emulator answers in the driver's thread, so a loaded machine
            cannot starve the emulator's thread past the packet timeout (measured on the 2-core
            machine at load 8: the thread's answer came up to 48 ms after the 34 ms timeout began).

    ``initial``: the joints' starting values, rad (default: the middle of the limits).
    """

    def __init__(self, joints: list[JointConfig], seed: int = 0, initial: dict[str, float] | None = None) -> None:
        from rig.dynamixel_tables import model_spec
        from rig.sim.clock import SimClock
        from rig.sim.dynamixel_emulator import DynamixelEmulator, EmulatedServo, SimServoPhysics
        from rig.sim.servo import SimServo

        # the servos' own clock: the emulator's thread advances them, never the rig's clock
        # (its scheduled camera exposures belong to the main thread)
        clock = SimClock(realtime=True)
        self.emulators: dict[float, DynamixelEmulator] = {}
        self.configs: list[JointConfig] = []
        self.physics: dict[str, SimServoPhysics] = {}
        self.ids: dict[str, tuple[DynamixelEmulator, int]] = {}
        self.answerers: dict[str, object] = {}
        try:
            for j in joints:
                spec = model_spec(j.model)
                emu = self.emulators.get(spec.protocol)
                if emu is None:
                    emu = self.emulators[spec.protocol] = DynamixelEmulator()
                    self.answerers[emu.port] = emu.answer
                q0 = (initial or {}).get(j.name)
                sim = SimServo(dataclasses.replace(j, servo="sim"), clock, seed=seed, initial=q0)
                ph = SimServoPhysics(sim, j.rad_per_tick, j.zero_tick)
                emu.add(EmulatedServo(j.id, j.model, position=ph.position(time.monotonic()), physics=ph))
                self.physics[j.name] = ph
                self.ids[j.name] = (emu, j.id)
                self.configs.append(dataclasses.replace(j, servo="dynamixel", port=emu.port, baudrate=1_000_000,
                                                        sim={}))
        except BaseException:
            self.close()
            raise

    def truth(self) -> dict[str, float]:
        """The emulated joints' true values now, ``{name: rad}``."""
        return {n: ph.true_q() for n, ph in self.physics.items()}

    def close(self) -> None:
        for emu in self.emulators.values():
            emu.close()
