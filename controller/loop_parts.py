"""A loop's parts, built in one place: the plants, the joint limits, the control law and the filter.

``controller.servo_loop.build_loop`` puts a live (or replayed) loop together from them; replay's
fresh filter and smoother (``controller.replay``) take the same plants and filter settings; a
calibration (``controller.calibration``) enters only here.

- Plants: the nominal plant of each joint (``ServoPlant.nominal``), or, with a calibration, the
  compensated, ideal servo with the fitted lag, dead time and speed (:func:`loop_plants`).
- Limits: the rig's, and behind a calibration's compensation what it leaves inside the servo's own
  limits (:func:`loop_limits`).
- Law: ``ControlLaw.build`` at the camera's frame period with the camera latency plus the compute
  budget as the loop delay (:func:`camera_latency`, :data:`COMPUTE_BUDGET`).
- Sensor: the model seen through the rig's joints, its other readings ignored and said once in
  the loop's events; a rig joint it cannot read is refused (``controller.rig_sensor``).
- Filter: ``estimation.JointFilter`` with its defaults (the loop's tuning), the plants' lag, dead
  time and speed in joint rad and an ideal static map (the loop tells it joint-space goals), and
  the sensor's blind σ (:func:`loop_filter`, :func:`loop_filter_settings`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

from controller.blind import blind_sigma
from controller.limits import JointLimits, limits_from_rig
from controller.plant import ServoPlant
from controller.rig_sensor import ignored_note, sensor_for_rig

COMPUTE_BUDGET = 0.015  # s: the loop's compute bound (sensor + filter + control + telemetry), p99


def loop_plants(joint_cfgs, calib: dict | None = None) -> dict[str, ServoPlant]:
    """``{joint: ServoPlant}`` for the rig's joint configurations (``rig.rigfile.JointConfig``):
    nominal, or calibrated where the calibration (a loaded ``CALIB.toml`` dict) covers the joint."""
    plants = {j.name: ServoPlant.nominal(j) for j in joint_cfgs}
    if calib is not None:
        from controller.calibration import plant_figures

        for n in plants:
            if n in calib["joint"]:
                plants[n] = plants[n].calibrated(plant_figures(calib, n))
    return plants


def loop_filter_params(plants: Mapping) -> dict[str, dict[str, float]]:
    """``estimation.JointFilter(params=)`` for the loop's plants (``{joint: ServoPlant}``): their
    lag, dead time, and speed and dead band in joint rad, with an ideal static map (the loop tells
    the filter joint-space goals)."""
    return {n: {"tau": p.tau, "dead_time": p.dead_time, "max_speed": abs(p.gain) * p.max_speed,
                "deadband": abs(p.gain) * p.deadband} for n, p in plants.items()}


def loop_filter_settings(sensor=None, filter_kw: dict | None = None) -> dict:
    """``JointFilter`` keywords of a loop: its defaults, the sensor's blind σ as ``wide_sigma``
    (``controller.blind.blind_sigma``), then ``filter_kw``."""
    return {"wide_sigma": blind_sigma(sensor), **(filter_kw or {})}


def loop_filter(joints, plants: Mapping, sensor=None, filter_kw: dict | None = None):
    """The loop's ``estimation.JointFilter`` over ``joints`` for ``plants``."""
    from estimation import JointFilter

    return JointFilter(list(joints), loop_filter_params(plants), **loop_filter_settings(sensor, filter_kw))


def camera_latency(camera, fps: float, calib: dict | None = None) -> float:
    """s from image time to frame in hand, the loop's vision delay: the calibration's measured
    ``camera_latency``, else the camera's own ``latency`` (the simulated camera), else one frame
    period (a real camera)."""
    cam_latency = getattr(camera, "latency", None)
    latency = float(cam_latency) if cam_latency is not None else 1.0 / fps
    if calib is not None:
        head = calib.get("calibration", {})
        # the camera's measured delivery; the loop's own computation is COMPUTE_BUDGET. The
        # calibration's vision_latency also holds the network's median wall-clock time on the
        # machine that calibrated: counted twice, and it made two calibrated runs differ (files
        # written before camera_latency existed still use it)
        latency = float(head.get("camera_latency", head.get("vision_latency", latency)))
    return latency


def loop_limits(cfg, plants: Mapping, calib: dict | None = None) -> dict[str, JointLimits]:
    """The rig's joint limits for ``plants`` (``controller.limits.limits_from_rig``), kept behind
    a calibration's compensation to what it leaves inside each servo's own limits."""
    limits = limits_from_rig(cfg, plants=plants)
    if calib is None:
        return limits
    # Behind a compensation the servo is sent (q − offset)/gain ± (deadband + backlash/2): keep the
    # joint range to what that leaves inside the servo's own limits, or a target near a limit
    # becomes a goal the servo refuses (an angle-limit ServoError, torque off).
    for j in cfg.joints:
        c = calib["joint"].get(j.name)
        if c is None:
            continue
        slack = float(c["deadband"]) + float(c["backlash"]) / 2
        ends = sorted(float(c["offset"]) + float(c["gain"]) * u for u in (j.min + slack, j.max - slack))
        lim = limits[j.name]
        lo, hi = max(lim.lo, ends[0]), min(lim.hi, ends[1])
        if not lo < hi:  # no joint value the servo can reach through this compensation
            from controller.calibration import CalibrationError

            raise CalibrationError(
                f"calibration of joint {j.name!r}: offset {float(c['offset']):g} rad, gain {float(c['gain']):g} "
                f"and slack {slack:g} rad leave no range inside the servo's limits [{j.min:g}, {j.max:g}] rad; "
                "check the rig file's limits or run `i2j calibrate` again")
        limits[j.name] = JointLimits(j.name, lo, hi, lim.rate)
    return limits


@dataclass
class LoopParts:
    """What ``build_loop`` ties together: ``servos`` (compensated behind a calibration),
    ``plants``, ``limits``, ``law``, ``filter``, the ``camera``, the ``sensor`` seen through the
    rig's joints (``controller.rig_sensor``) and ``notes``, the events the loop says once at its
    start (the model's readings it ignores)."""

    servos: dict
    plants: dict
    limits: dict
    law: object
    filter: object
    camera: object
    sensor: object = None
    notes: list = field(default_factory=list)


def loop_parts(rig, sensor, *, calib: dict | None = None, camera=None, filter_kw: dict | None = None,
               law_kw: dict | None = None) -> LoopParts:
    """The parts of a loop for an open ``rig.assembly.Rig`` and a joint sensor (``calib``: a
    loaded calibration dict or None; ``camera`` replaces the rig's). A sensor that reads more
    joints than the rig wires is seen through the rig's (``controller.rig_sensor``); one that
    cannot read a rig joint is refused (``TargetError``)."""
    from controller.law import ControlLaw

    cfg = rig.cfg
    joints = [j.name for j in cfg.joints]
    notes = [n for n in (ignored_note(sensor, joints),) if n]
    sensor = sensor_for_rig(sensor, joints)
    servos = dict(rig.servos)
    if calib is not None:
        from controller.calibration import compensated_servos

        servos = compensated_servos(calib, servos)
    plants = loop_plants(cfg.joints, calib)
    camera = rig.camera if camera is None else camera
    fps = float(getattr(camera, "fps", None) or cfg.camera.fps)
    delay = camera_latency(camera, fps, calib) + COMPUTE_BUDGET
    limits = loop_limits(cfg, plants, calib)
    law = ControlLaw.build(plants, {n: (lim.lo, lim.hi) for n, lim in limits.items()}, dt=1.0 / fps,
                           loop_delay=delay, **(law_kw or {}))
    return LoopParts(servos, plants, limits, law, loop_filter(joints, plants, sensor, filter_kw), camera, sensor, notes)
