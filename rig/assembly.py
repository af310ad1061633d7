"""A rig put together from its rig file: camera, servos, gripper and clock, real or simulated.

``open_rig(cfg)`` gives a :class:`Rig` for any :class:`rig.rigfile.RigConfig`: simulated joints
become :class:`rig.sim.SimServo` on a :class:`rig.sim.SimClock`; Dynamixel joints go through
``rig.dynamixel.DynamixelServo.from_configs`` (joints on one port share a bus); camera ``"sim"``
becomes a :class:`rig.sim.SimCamera` filming the simulated arm, any other source an
``rig.camera.OpenCVCamera``; a ``[gripper]`` table an ``rig.gripper.Gripper``. A part that fails to
open closes the parts opened before it.

Hardware in the loop: emulated joints (``servo = "emulated"``, :mod:`rig.sim.hil`) are simulated
servos behind the Dynamixel emulator on a pseudo-terminal, opened with the rig and closed after
its servos; they are driven through the real ``DynamixelServo``, the camera ``"sim"`` films their
true positions, and everything runs on the wall clock. Faults (``rig.faults``) can be injected on
such a rig while it runs; the rig file's ``on_stop`` says whether closing turns torque off (the
default) or leaves the servos holding.
"""

from __future__ import annotations

import logging
from typing import Any

from rig.camera import Camera
from rig.errors import PortLostError, RigFileError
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
                 gripper: Any = None, arm: Any = None, emulated: Any = None, faults: Any = None) -> None:
        self.cfg, self.camera, self.servos, self.clock, self.gripper, self.arm = cfg, camera, servos, clock, gripper, arm
        self.emulated = emulated   # rig.sim.hil.EmulatedJoints of a hardware-in-the-loop rig, or None
        self.faults = faults       # rig.faults.FaultSchedule running on this rig, or None
        self._closed = False

    @property
    def joints(self) -> list[str]:
        return list(self.servos)

    def truth(self) -> dict[str, float] | None:
        """The true joint values now (rad) on a simulated or emulated rig; None on real hardware."""
        if self.emulated is not None:
            return self.emulated.truth()
        return self.arm.state() if self.arm is not None else None

    def close(self) -> None:
        """Torque off on every servo (``on_stop = "hold"``: they keep holding), then release servos,
        camera, gripper and the emulated buses (each tried, errors kept)."""
        if self._closed:
            return
        self._closed = True
        if self.faults is not None:
            self.faults.cancel()
        hold = self.cfg.on_stop == "hold"
        errors: list[BaseException] = []
        for s in self.servos.values():
            try:
                _release(s, hold)
            except PortLostError:  # the error that lost the port was reported where it happened
                pass
            except Exception as e:  # keep releasing the rest
                errors.append(e)
        for part in (self.camera, self.gripper, self.emulated):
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


def _release(servo: Servo, hold: bool) -> None:
    """Close one servo: torque off first, or (``hold``) leave it holding its goal where it can."""
    if not hold:
        try:
            servo.torque(False)
        finally:
            servo.close()
        return
    try:
        servo.close(torque_off=False)
    except TypeError:  # a servo that cannot be left holding (simulated) closes as it does
        servo.close()


def _check_filmable(cfg: RigConfig, sim_joints, emu_joints, hw_joints) -> None:
    """The simulated camera films simulated or emulated joints named as it draws them, not both kinds
    and no real servo: RigFileError otherwise."""
    if emu_joints and sim_joints:
        raise RigFileError(f"{cfg.path}: joints {[j.name for j in sim_joints]} are simulated and "
                           f"{[j.name for j in emu_joints]} emulated; the camera films one or the other: make "
                           "them all servo = \"emulated\" (or all \"sim\")")
    if hw_joints:
        raise RigFileError(f"{cfg.path}: camera source \"sim\" films the simulated arm, but joints "
                           f"{[j.name for j in hw_joints]} are Dynamixel servos; use a real camera, or servo = \"sim\"")
    strange = [j.name for j in sim_joints + emu_joints if j.name not in SIM_JOINTS]
    if strange:
        raise RigFileError(f"{cfg.path}: the simulated camera draws joints {list(SIM_JOINTS)} only; "
                           f"rename joint(s) {strange}")


def _open_emulated(emu_joints, seed: int):
    """The emulated buses of a hardware-in-the-loop rig's joints (``rig.sim.hil.EmulatedJoints``),
    the joints starting where the simulated rig's do."""
    from rig.sim.arm import DEFAULT_Q
    from rig.sim.hil import EmulatedJoints

    return EmulatedJoints(emu_joints, seed=seed, initial={
        j.name: DEFAULT_Q[j.name] for j in emu_joints if j.name in DEFAULT_Q and j.min <= DEFAULT_Q[j.name] <= j.max})


def _open_camera(cfg: RigConfig, clock: SimClock, state, params, seed: int, randomize: bool, camera_kw):
    """The rig's camera: ``"sim"`` films ``state()`` (the true joints), any other source is an
    ``rig.camera.OpenCVCamera`` whose frame times are on the rig's clock."""
    if cfg.camera.source == "sim":
        from rig.sim.camera import SimCamera

        return SimCamera(state, clock, cfg.camera.width, cfg.camera.height, cfg.camera.fps, seed=seed,
                         randomize=randomize, **{"params": params, **(camera_kw or {})})
    from rig.camera import OpenCVCamera

    # Frame times on the rig's clock: the loop and calibration compare them with clock.now().
    return OpenCVCamera.from_config(cfg.camera, time_origin=clock.origin)


def open_rig(cfg: RigConfig, *, realtime: bool = False, seed: int = 0, randomize: bool = False,
             camera_kw: dict | None = None, servo_kw: dict | None = None, faults: Any = None) -> Rig:
    """Open every part of ``cfg``.

    Args:
        cfg: from :func:`rig.rigfile.load_rig` (``"sim"`` is the built-in simulated rig).
        realtime: run the simulated parts in real time (demos); real hardware always is.
        seed: seeds the simulated camera and servos (same seed, same frames).
        randomize: domain randomisation of the simulated camera.
        camera_kw: extra arguments for :class:`rig.sim.SimCamera` (``latency``, ``drop``, ``noise``).
        servo_kw: extra arguments for every :class:`rig.sim.SimServo` (``drop``, ``encoder``).
        faults: a ``rig.faults.FaultPlan`` to run on this rig (hardware in the loop only; default:
            the plan the command line made active with ``rig.faults.active``), its times counted from now.
    """
    from rig import faults as fault_plans

    plan = faults if faults is not None else fault_plans.active_plan()
    if plan is not None:
        plan.check_rig(cfg)
    sim_joints = [j for j in cfg.joints if j.servo == "sim"]
    emu_joints = [j for j in cfg.joints if j.servo == "emulated"]
    hw_joints = [j for j in cfg.joints if j.servo == "dynamixel"]
    if cfg.camera.source == "sim":
        _check_filmable(cfg, sim_joints, emu_joints, hw_joints)
    clock = SimClock(realtime=realtime or bool(hw_joints) or bool(emu_joints) or cfg.camera.source != "sim")
    opened: list[Any] = []
    try:
        servos, arm, emulated, hw_joints = _open_servos(cfg, clock, sim_joints, emu_joints, hw_joints, seed, servo_kw,
                                                        opened)
        state = emulated.truth if emulated is not None else (arm.state if arm is not None else None)
        camera = _open_camera(cfg, clock, state, arm.params if arm is not None else None, seed, randomize, camera_kw)
        opened.append(camera)
        gripper = None
        if cfg.gripper is not None:
            from rig.gripper import Gripper

            gripper = Gripper.from_config(cfg.gripper)
            opened.append(gripper)
        schedule = None
        if plan is not None and plan.faults:
            schedule = plan.start(emulated)
            camera = schedule.wrap_camera(camera)
    except BaseException:
        for part in reversed(opened):
            try:
                part.close()
            except Exception:
                pass
        raise
    return Rig(cfg, camera, servos, clock, gripper, arm if (arm is not None and not hw_joints) else None,
               emulated=emulated, faults=schedule)


def _open_servos(cfg: RigConfig, clock: SimClock, sim_joints: list, emu_joints: list, hw_joints: list, seed: int,
                 servo_kw: dict | None, opened: list) -> tuple[dict[str, Servo], Any, Any, list]:
    """Every servo of ``cfg``, in its joints' order; each part opened is appended to ``opened``
    (for the caller to close should a later part fail) → ``(servos, simulated arm or None,
    emulated buses or None, the joints driven through the Dynamixel driver)``."""
    servos: dict[str, Servo] = {}
    arm = emulated = None
    if emu_joints:
        emulated = _open_emulated(emu_joints, seed)
        opened.append(emulated)
        hw_joints = hw_joints + emulated.configs
    if sim_joints:
        from rig.sim.sim_arm import SimArm

        sub = RigConfig(camera=cfg.camera, joints=sim_joints, gripper=None, path=cfg.path)
        arm = SimArm(sub, clock, seed=seed, **(servo_kw or {}))
        opened.append(arm)
        servos.update(arm.servos)
    if hw_joints:
        from rig.dynamixel import DynamixelServo

        made = DynamixelServo.from_configs(hw_joints, answerers=emulated.answerers if emulated is not None else None)
        opened.extend(made)
        servos.update({j.name: s for j, s in zip(hw_joints, made)})
    return {j.name: servos[j.name] for j in cfg.joints}, arm, emulated, hw_joints
