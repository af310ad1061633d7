"""``i2j rig check`` and ``i2j rig move``: find every part of a rig, and move one joint open loop.

``i2j rig check`` (:func:`check_rig`) reports every part — each joint (model number, present, position), the camera (ok,
width, height) and the gripper — and does not stop at the first failure; exit status 1 when any
part is missing. ``i2j rig move`` (:func:`move_joint`) refuses a target outside the joint's rig-file limits (exit status 2),
sends it, and waits until the encoder reaches it (exit status 1 if it does not in time).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

from rig.errors import HardwareError, I2JError, RigFileError
from rig.rigfile import JointConfig, RigConfig

log = logging.getLogger(__name__)


class TargetError(I2JError):
    """A target outside the joint limits (bad input: exit status 2)."""


def _err(e: BaseException) -> str:
    return str(e) or type(e).__name__


# ---------------------------------------------------------------------------------------------
# check


def _check_dynamixel(joints: list[JointConfig]) -> dict[str, dict]:
    """Every Dynamixel joint, port by port; a port that fails marks its joints missing, the rest go on."""
    from rig.dynamixel import DynamixelBus
    from rig.dynamixel_tables import model_name, model_spec

    out: dict[str, dict] = {}
    by_port: dict[str, list[JointConfig]] = {}
    for j in joints:
        by_port.setdefault(j.port, []).append(j)
    for port, group in by_port.items():
        spec0 = model_spec(group[0].model)
        try:
            bus = DynamixelBus(port, group[0].baudrate, spec0.protocol, retries=2).open()
        except I2JError as e:
            for j in group:
                out[j.name] = {"servo": "dynamixel", "port": port, "id": j.id, "model": j.model,
                               "model_number": None, "present": False, "position": None, "error": _err(e)}
            continue
        try:
            for j in group:
                r: dict[str, Any] = {"servo": "dynamixel", "port": port, "id": j.id, "model": j.model,
                                     "model_number": None, "present": False, "position": None}
                out[j.name] = r
                spec = model_spec(j.model)
                if spec.protocol != bus.protocol:
                    r["error"] = f"{j.model} speaks Protocol {spec.protocol}; the other joints on {port} use {bus.protocol}"
                    continue
                try:
                    number = bus.ping(j.id)
                    r["model_number"] = number
                    if number not in spec.model_numbers:
                        r["error"] = (f"id {j.id} is model number {number} ({model_name(number) or 'unknown'}), "
                                      f"the rig file says {j.model} ({'/'.join(map(str, spec.model_numbers))})")
                        continue
                    bus.models[j.id] = j.model
                    ticks = bus.read(j.id, "present_position")
                    r["present"] = True
                    r["ticks"] = ticks
                    r["position"] = (ticks - j.zero_tick) * j.rad_per_tick
                    r["torque"] = bool(bus.read(j.id, "torque_enable"))
                except I2JError as e:
                    r["error"] = _err(e)
        finally:
            # Checking must not change the rig: leave the torque as it was (close() turns it off on
            # every attached id, so detach them first, also when the check itself failed).
            bus.models.clear()
            bus.close()
    return out


def _check_camera(cfg: RigConfig) -> dict:
    from rig.camera import OpenCVCamera

    out: dict[str, Any] = {"source": cfg.camera.source, "ok": False, "width": None, "height": None}
    try:
        with OpenCVCamera.from_config(cfg.camera) as cam:
            f = cam.read()
            out.update(ok=True, width=int(f.image.shape[1]), height=int(f.image.shape[0]))
            if (out["width"], out["height"]) != (cfg.camera.width, cfg.camera.height):
                out["note"] = f"asked for {cfg.camera.width}x{cfg.camera.height}"
    except I2JError as e:
        out["error"] = _err(e)
    return out


def _check_gripper(cfg: RigConfig) -> dict:
    from rig.gripper import Gripper

    out: dict[str, Any] = {"port": cfg.gripper.port, "ok": False, "on": None}
    try:
        with Gripper.from_config(cfg.gripper) as g:
            out.update(ok=True, on=g.state())
    except I2JError as e:
        out["error"] = _err(e)
    return out


def _check_sim(cfg: RigConfig) -> dict:
    from rig.assembly import open_rig

    out: dict[str, Any] = {"joints": {}, "camera": {"source": "sim", "ok": False, "width": None, "height": None}}
    with open_rig(cfg) as rig:
        for name, s in rig.servos.items():
            q = s.read()
            out["joints"][name] = {"servo": "sim", "model_number": None, "present": True,
                                   "position": None if q is None else float(q)}
        f = rig.camera.read()
        out["camera"].update(ok=True, width=int(f.image.shape[1]), height=int(f.image.shape[0]))
    return out


def _check_hil(cfg: RigConfig) -> dict:
    """A hardware-in-the-loop rig: its emulated buses opened, every emulated servo (and any real
    Dynamixel one) found through the real driver (ping, model number, position); the camera
    checked as :func:`_camera_report` does, a simulated one filming the emulated joints."""
    from rig.dynamixel_tables import model_spec
    from rig.sim.hil import EmulatedJoints

    emulated = EmulatedJoints([j for j in cfg.joints if j.servo == "emulated"])
    try:
        found = _check_dynamixel(emulated.configs + [j for j in cfg.joints if j.servo == "dynamixel"])
        for j in cfg.joints:
            if j.servo == "emulated" and j.name in found:
                spec = model_spec(j.model)
                found[j.name].update(servo="emulated", protocol=spec.protocol,
                                     mode="joint (300°)" if spec.protocol == 1.0 else "extended position (multi-turn)")
        camera = _camera_report(cfg, emulated.truth)
    finally:
        emulated.close()
    return {"joints": {j.name: found[j.name] if j.name in found else _sim_joint() for j in cfg.joints},
            "camera": camera}


def _sim_joint() -> dict:
    return {"servo": "sim", "model_number": None, "present": True, "position": None}


def _camera_report(cfg: RigConfig, truth=None) -> dict:
    """The camera of a rig with Dynamixel or emulated joints: a real one through :func:`_check_camera`;
    ``"sim"`` films the emulated joints (``truth``: their true positions) when every joint is
    emulated or simulated, and is a missing camera beside a real Dynamixel joint."""
    if cfg.camera.source != "sim":
        return _check_camera(cfg)
    if truth is None or any(j.servo == "dynamixel" for j in cfg.joints):
        return {"source": "sim", "ok": False, "width": None, "height": None,
                "error": "camera \"sim\" films the simulated arm only; this rig has Dynamixel joints"}
    from rig.sim.camera import SimCamera
    from rig.sim.clock import SimClock

    f = SimCamera(truth, SimClock(realtime=True), cfg.camera.width, cfg.camera.height, cfg.camera.fps).read()
    return {"source": "sim", "ok": True, "width": int(f.image.shape[1]), "height": int(f.image.shape[0])}


def check_rig(cfg: RigConfig) -> dict:
    """Report every part of ``cfg``: ``{"joints": {...}, "camera": {...}, ["gripper": {...}], "missing": [...]}``."""
    if cfg.is_sim:
        out = _check_sim(cfg)
    elif cfg.is_hil:
        out = _check_hil(cfg)
    else:
        hw = [j for j in cfg.joints if j.servo == "dynamixel"]
        found = _check_dynamixel(hw) if hw else {}
        out = {"joints": {j.name: found[j.name] if j.servo != "sim" else _sim_joint() for j in cfg.joints},
               "camera": _camera_report(cfg)}
    if cfg.gripper is not None:
        out["gripper"] = _check_gripper(cfg)
    missing = [f"joint {n}" for n, r in out["joints"].items() if not r["present"]]
    if not out["camera"]["ok"]:
        missing.append("camera")
    if "gripper" in out and not out["gripper"]["ok"]:
        missing.append("gripper")
    out["missing"] = missing
    return out


# ---------------------------------------------------------------------------------------------
# move


def check_target(j: JointConfig, q: float) -> None:
    if not math.isfinite(q) or not j.min <= q <= j.max:
        raise TargetError(f"target {q} rad for joint {j.name!r} is outside its limits [{j.min}, {j.max}] rad "
                          "(rig file min/max); nothing was moved")


def move_joint(cfg: RigConfig, name: str, q: float, *, timeout: float | None = None, tolerance: float | None = None,
               hold: bool = False) -> dict:
    """Send joint ``name`` to ``q`` (rad) open loop and wait for the encoder (rad, s in the result)."""
    j = cfg.joint(name)
    check_target(j, q)
    speed = j.sim_value("max_speed") if j.servo in ("sim", "emulated") else None
    if j.servo == "emulated":
        import dataclasses

        from rig.assembly import open_rig
        from rig.dynamixel_tables import model_spec

        tol = tolerance if tolerance is not None else max(0.01, 3 * abs(j.rad_per_tick))
        # --hold on an emulated rig: the servos are left holding until the emulator goes with the process
        rig = open_rig(dataclasses.replace(cfg, on_stop="hold") if hold else cfg)
        servo = rig.servos[name]
        clock_sleep, now = time.sleep, time.monotonic
        closer = rig
    elif j.servo == "dynamixel":
        from rig.dynamixel import DynamixelServo
        from rig.dynamixel_tables import model_spec

        spec = model_spec(j.model)
        speed = spec.max_speed * abs(j.rad_per_tick) / spec.rad_per_tick
        tol = tolerance if tolerance is not None else max(0.01, 3 * abs(j.rad_per_tick))
        servo = DynamixelServo.from_config(j)
        clock_sleep, now = time.sleep, time.monotonic
        closer = servo
    else:
        from rig.assembly import open_rig

        tol = tolerance if tolerance is not None else 0.02
        rig = open_rig(cfg)
        servo = rig.servos[name]
        clock_sleep, now = rig.clock.sleep, rig.clock.now
        closer = rig
    try:
        start = servo.read()
        t0 = now()
        if timeout is None:
            timeout = 2.0 + (abs(q - start) / speed * 2 if start is not None and speed else 5.0)
        servo.command(q)
        final = servo.read()
        reached = None
        if final is not None:
            while abs(final - q) > tol and now() - t0 < timeout:
                clock_sleep(0.02)
                final = servo.read()
            reached = abs(final - q) <= tol
        elapsed = now() - t0
    finally:
        if hold and j.servo == "dynamixel":
            servo.close(torque_off=False)  # the servo keeps holding the target
        else:
            closer.close()
    out = {"joint": name, "target": q, "start": start, "final": final,
           "error": None if final is None else final - q, "reached": reached, "time_s": elapsed,
           "tolerance": tol, "held": bool(hold and j.servo == "dynamixel")}
    out["exit_code"] = 1 if reached is False else 0
    return out


__all__ = ["TargetError", "check_rig", "check_target", "move_joint", "HardwareError"]
