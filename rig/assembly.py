"""A rig put together from its rig file: camera, servos, gripper and clock, real or simulated.

``open_rig(cfg)`` gives a :class:`Rig` for any :class:`rig.rigfile.RigConfig`: simulated joints
become :class:`rig.sim.SimServo` on a :class:`rig.sim.SimClock`; Dynamixel joints go through
``rig.dynamixel.DynamixelServo.from_configs`` (joints on one port share a bus); camera ``"sim"``
becomes a :class:`rig.sim.SimCamera` filming the simulated arm, any other source an
``rig.camera.OpenCVCamera``; a ``[gripper]`` table an ``rig.gripper.Gripper``. A part that fails to
open closes the parts opened before it.
"""

from __future__ import annotations

import logging
from typing import Any

from rig.camera import Camera
from rig.errors import RigFileError
from rig.rigfile import RigConfig
from rig.servo import Servo
from rig.sim.clock import SimClock

log = logging.getLogger(__name__)

SIM_JOINTS = ("a", "b")   # the joints the simulated camera can draw


class Rig:
    """An open rig. Use as a context manager; ``close()`` turns torque off and releases everything.

    Attributes:
        cfg: the rig file's contents. camera: a :class:`rig.Camera`. servos: ``{joint name: Servo}``
        in rig-file order. gripper: the gripper or None. clock: the :class:`SimClock` every part runs
        on (real time for real hardware). arm: the :class:`rig.sim.SimArm` of a simulated rig, or None.
    """

    def __init__(self, cfg: RigConfig, camera: Camera, servos: dict[str, Servo], clock: SimClock,
                 gripper: Any = None, arm: Any = None) -> None:
        self.cfg, self.camera, self.servos, self.clock, self.gripper, self.arm = cfg, camera, servos, clock, gripper, arm
        self._closed = False

    @property
    def joints(self) -> list[str]:
        return list(self.servos)

    def truth(self) -> dict[str, float] | None:
        """The true joint values now (rad) on a simulated rig; None on real hardware."""
        return self.arm.state() if self.arm is not None else None

    def close(self) -> None:
        """Torque off on every servo, then release servos, camera and gripper (each tried, errors kept)."""
        if self._closed:
            return
        self._closed = True
        errors: list[BaseException] = []
        for s in self.servos.values():
            for step in (lambda: s.torque(False), s.close):
                try:
                    step()
                except Exception as e:  # keep releasing the rest
                    errors.append(e)
        for part in (self.camera, self.gripper):
            if part is not None:
                try:
                    part.close()
                except Exception as e:
                    errors.append(e)
        if errors:
            for e in errors[1:]:  # only the first is raised; the others would vanish unseen
                log.warning("closing the rig: %s: %s", type(e).__name__, e)
            raise errors[0]

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.close()
        except Exception as e:
            if exc_type is None:
                raise
            # The error that ended the run is the one to report; a failed release after it is logged.
            log.warning("closing the rig after %s also failed: %s", exc_type.__name__, e)


def open_rig(cfg: RigConfig, *, realtime: bool = False, seed: int = 0, randomize: bool = False,
             camera_kw: dict | None = None, servo_kw: dict | None = None) -> Rig:
    """Open every part of ``cfg``.

    Args:
        cfg: from :func:`rig.rigfile.load_rig` (``"sim"`` is the built-in simulated rig).
        realtime: run the simulated parts in real time (demos); real hardware always is.
        seed: seeds the simulated camera and servos (same seed, same frames).
        randomize: domain randomisation of the simulated camera.
        camera_kw: extra arguments for :class:`rig.sim.SimCamera` (``latency``, ``drop``, ``noise``).
        servo_kw: extra arguments for every :class:`rig.sim.SimServo` (``drop``, ``encoder``).
    """
    sim_joints = [j for j in cfg.joints if j.servo == "sim"]
    hw_joints = [j for j in cfg.joints if j.servo == "dynamixel"]
    if cfg.camera.source == "sim":
        if hw_joints:
            raise RigFileError(f"{cfg.path}: camera source \"sim\" films the simulated arm, but joints "
                               f"{[j.name for j in hw_joints]} are Dynamixel servos; use a real camera, or servo = \"sim\"")
        strange = [j.name for j in sim_joints if j.name not in SIM_JOINTS]
        if strange:
            raise RigFileError(f"{cfg.path}: the simulated camera draws joints {list(SIM_JOINTS)} only; "
                               f"rename joint(s) {strange}")
    clock = SimClock(realtime=realtime or bool(hw_joints) or cfg.camera.source != "sim")
    opened: list[Any] = []
    try:
        servos: dict[str, Servo] = {}
        arm = None
        if sim_joints:
            from rig.sim.sim_arm import SimArm

            sub = RigConfig(camera=cfg.camera, joints=sim_joints, gripper=None, path=cfg.path)
            arm = SimArm(sub, clock, seed=seed, **(servo_kw or {}))
            opened.append(arm)
            servos.update(arm.servos)
        if hw_joints:
            from rig.dynamixel import DynamixelServo

            made = DynamixelServo.from_configs(hw_joints)
            opened.extend(made)
            servos.update({j.name: s for j, s in zip(hw_joints, made)})
        servos = {j.name: servos[j.name] for j in cfg.joints}
        if cfg.camera.source == "sim":
            from rig.sim.camera import SimCamera

            camera = SimCamera(arm.state, clock, cfg.camera.width, cfg.camera.height, cfg.camera.fps, seed=seed,
                               randomize=randomize, **{"params": arm.params, **(camera_kw or {})})
        else:
            from rig.camera import OpenCVCamera

            # Frame times on the rig's clock: the loop and calibration compare them with clock.now().
            camera = OpenCVCamera.from_config(cfg.camera, time_origin=clock.origin)
        opened.append(camera)
        gripper = None
        if cfg.gripper is not None:
            from rig.gripper import Gripper

            gripper = Gripper.from_config(cfg.gripper)
            opened.append(gripper)
    except BaseException:
        for part in reversed(opened):
            try:
                part.close()
            except Exception:
                pass
        raise
    return Rig(cfg, camera, servos, clock, gripper, arm if (arm is not None and not hw_joints) else None)
