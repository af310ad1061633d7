"""The calibration file (``CALIB.toml``) and what the filter and the controller take from it.

``i2j calibrate`` writes it (``controller.calibrate``); the loop loads it with
:func:`load_calibration` and then

- drives its servos through :func:`compensated_servos` (:class:`CompensatedServo`, feed-forward of
  offset, gain, dead band and backlash by :class:`Compensator`), so the servo it sees is an ideal
  position servo in joint radians;
- takes that servo's plant from :func:`plant_figures` (for ``controller.plant.ServoPlant.calibrated``;
  ``controller.loop_parts`` builds the loop's plants, law and filter from it);
- :func:`process_model` gives the fitted linear response as a python-control transfer function.

Format (TOML; rad, s)::

    [calibration]
    format = 2                  # this file's version (format 1, one verdict for the file, still loads)
    trusted = false             # every joint asked is trusted (here: a is not)
    created = "2026-12-13T06:00:00Z"
    rig = "sim"                 # the rig file it was measured on
    model = "sim"               # the sensor model that measured it
    vision_latency = 0.004      # s, image time → measurement available (camera + network)
    camera_latency = 0.0        # s, image time → frame in hand (the camera's share; the loop's delay)

    [joint.b]
    trusted = true              # this joint's verdict: the loop uses its values
    offset = 0.1012             # rad: joint value at command 0
    gain = 1.049                # joint rad per commanded rad
    backlash = 0.118            # rad: total width of the slack, in command rad
    deadband = 0.0195           # rad: compliance margin, in command rad
    tau = 0.079                 # s: first-order time constant
    dead_time = 0.021           # s: transport delay command → motion
    max_speed = 6.1             # rad/s (command rad)
    static_map_trusted = false  # optional (default true): offset and gain are only the loop's start
    [joint.b.sigma]             # one standard error per value above (bootstrap)
    offset = 0.003
    ...
    [joint.b.fit]               # how good the fit was
    residual_rms = 0.021        # rad
    frames = 1410
    span = [-1.2, 1.4]          # command range swept, rad

    [joint.a]
    trusted = false             # refused: the loop drives a with its nominal plant
    reasons = ["the sensor sees it over 0.30 rad of command only ..."]
    [joint.a.fitted]            # the fit's values where there was one (not acted on)
    offset = 0.4
    ...

Each joint carries its own verdict: a refused joint no longer voids the others. A file is written
when at least one joint is trusted. :func:`load_calibration` returns the trusted joints under
``"joint"`` (what the loop acts on) and the refused ones under ``"untrusted"``; a format-1 file
(one ``trusted`` flag for the whole file, which had to be true) loads with every joint trusted.

The model behind the numbers is ``controller.servo_response``: joint
``q = offset + gain · slack(servo(u(t − dead_time)))``. A move up settles at
``offset + gain (u − deadband − backlash/2)``; compensation adds ``deadband + backlash/2`` in the
direction of motion and inverts the static map.

This module imports only the standard library, numpy and (for :func:`process_model`) python-control,
so the loop can load a calibration cheaply.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
from pathlib import Path
from typing import Any

from rig.rigfile import read_toml

FORMAT = 2
#: The formats this version reads: 1 (a verdict for the whole file) and 2 (a verdict per joint).
READS = (1, 2)
#: The values each joint table must carry (rad, s).
JOINT_KEYS = ("offset", "gain", "backlash", "deadband", "tau", "dead_time")
OPTIONAL_KEYS = ("max_speed",)


class CalibrationError(ValueError):
    """A calibration file is missing, malformed or untrusted (exit status 2), or a calibration
    run could not be trusted (raised by ``controller.calibrate`` with exit status 1)."""

    exit_code = 2


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML has no {v}; refusing to write a non-finite calibration value")
        return repr(float(f"{v:.6g}"))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _quote_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _toml_value(k)


def _file_joints(calib: dict) -> dict[str, dict]:
    """Every joint's table as the file holds it: the trusted (``"joint"``) with ``trusted = true``
    first, then the refused (``"untrusted"``) with ``trusted = false``."""
    out = {n: {"trusted": True, **{k: v for k, v in j.items() if k != "trusted"}} for n, j in calib["joint"].items()}
    for n, j in calib.get("untrusted", {}).items():
        out[n] = {"trusted": False, **{k: v for k, v in j.items() if k != "trusted"}}
    return out


def dumps(calib: dict) -> str:
    """The TOML text of a calibration dict (as :func:`load_calibration` returns it)."""
    head = calib["calibration"]
    lines = ["# i2j calibration (rad, s); written by `i2j calibrate`; format in controller/calibration.py", "",
             "[calibration]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in head.items()]
    for name, j in _file_joints(calib).items():
        lines += ["", f"[joint.{_quote_key(name)}]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in j.items() if not isinstance(v, dict)]
        for sub, table in j.items():
            if isinstance(table, dict):
                lines += [f"[joint.{_quote_key(name)}.{sub}]"]
                lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def save_calibration(calib: dict, path: str | os.PathLike) -> Path:
    """Write ``calib`` to ``path`` atomically (a crash leaves the old file or the new one); refused
    when it trusts no joint (nothing for a loop to use)."""
    if not calib.get("joint"):
        raise CalibrationError(f"refusing to write a calibration that trusts no joint to {path}")
    validate({"calibration": calib["calibration"], "joint": _file_joints(calib)}, str(path))
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(dumps(calib))
    os.replace(tmp, p)
    return p


def new_calibration(joints: dict[str, dict], *, rig: str, model: str, vision_latency: float,
                    camera_latency: float | None = None, untrusted: dict[str, dict] | None = None) -> dict:
    """A calibration dict from per-joint tables of the trusted joints (each with ``JOINT_KEYS``,
    optional ``sigma``/``fit``) and of the refused ones (``untrusted``: each with ``reasons``, a
    list of strings, and optional ``fitted`` values).

    ``vision_latency`` (s): image time → measurement available, the camera's delivery and the
    network's computation (wall clock); ``camera_latency`` (s): the delivery alone, on the rig's
    clock. The loop takes the latter for its delay and bounds its own computation separately
    (``controller.loop_parts.COMPUTE_BUDGET``)."""
    head = {
        "format": FORMAT,
        "trusted": not untrusted,
        "created": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "rig": str(rig),
        "model": str(model),
        "vision_latency": float(vision_latency),
    }
    if camera_latency is not None:
        head["camera_latency"] = float(camera_latency)
    return {"calibration": head, "joint": joints, "untrusted": dict(untrusted or {})}


def validate(calib: dict, where: str = "<calibration>") -> dict:
    """Check a calibration as its file holds it (every joint under ``"joint"``, each with its
    ``trusted`` flag; format 1: none, the file's flag for all); raise :class:`CalibrationError`
    naming the first problem."""
    head = calib.get("calibration")
    if not isinstance(head, dict):
        raise CalibrationError(f"{where}: no [calibration] table; is this a file written by `i2j calibrate`?")
    if head.get("format") not in READS:
        raise CalibrationError(f"{where}: format = {head.get('format')!r}; this version of i2j reads formats "
                               f"{', '.join(map(str, READS))}. Run `i2j calibrate` again to write a current file")
    if head.get("format") == 1 and head.get("trusted") is not True:
        raise CalibrationError(f"{where}: the calibration is not marked trusted; run `i2j calibrate` again")
    if not isinstance(head.get("trusted", True), bool):
        raise CalibrationError(f"{where} [calibration]: trusted = {head['trusted']!r} must be true or false")
    for k in ("vision_latency", "camera_latency"):
        v = head.get(k, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
            raise CalibrationError(f"{where} [calibration]: {k} = {v!r} must be a number of seconds ≥ 0")
    joints = calib.get("joint")
    if not isinstance(joints, dict) or not joints:
        raise CalibrationError(f"{where}: needs at least one [joint.NAME] table")
    for name, j in joints.items():
        if not isinstance(j, dict):
            raise CalibrationError(f"{where}: joint.{name} = {j!r} must be a table")
        trusted = j.get("trusted", True) if head.get("format") != 1 else True
        if not isinstance(trusted, bool):
            raise CalibrationError(f"{where} [joint.{name}]: trusted = {trusted!r} must be true or false")
        if trusted:
            _validate_values(j, f"{where} [joint.{name}]")
        elif not isinstance(j.get("reasons"), list) or not all(isinstance(r, str) for r in j["reasons"]):
            raise CalibrationError(f"{where} [joint.{name}]: an untrusted joint needs reasons = [\"...\"] (strings)")
    if not any(j.get("trusted", True) or head.get("format") == 1 for j in joints.values()):
        raise CalibrationError(f"{where}: the calibration is not marked trusted for any joint; run `i2j calibrate` again")
    return calib


def _validate_values(j: dict, where: str) -> None:
    """The values of one trusted joint's table: ``JOINT_KEYS`` finite, in range."""
    for k in JOINT_KEYS:
        v = j.get(k)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise CalibrationError(f"{where}: {k} = {v!r} must be a finite number")
    if j["gain"] == 0:
        raise CalibrationError(f"{where}: gain must not be 0")
    if j["tau"] <= 0:
        raise CalibrationError(f"{where}: tau = {j['tau']} must be > 0 s")
    for k in ("backlash", "deadband", "dead_time"):
        if j[k] < 0:
            raise CalibrationError(f"{where}: {k} = {j[k]} must be ≥ 0")
    if not isinstance(j.get("static_map_trusted", True), bool):
        raise CalibrationError(f"{where}: static_map_trusted = {j['static_map_trusted']!r} must be true or false")


def load_calibration(path: str | os.PathLike) -> dict:
    """Read and check a ``CALIB.toml``.

    Returns ``{"calibration": {...}, "joint": {name: {"offset", "gain", "backlash", "deadband",
    "tau", "dead_time", ["max_speed"], "sigma": {...}, "fit": {...}}}, "untrusted": {name:
    {"reasons": [...], ["fitted": {...}]}}}`` (rad, s): the loop acts on ``"joint"`` alone.
    """
    p = Path(path)
    data = read_toml(p, "calibration file", "write one with "
                     "`i2j calibrate --rig RIG --model MODEL --out CALIB.toml`", CalibrationError)
    validate(data, str(p))
    old = data["calibration"]["format"] == 1
    trusted = {n: {k: v for k, v in j.items() if k != "trusted"} for n, j in data["joint"].items()
               if old or j.get("trusted", True)}
    refused = {n: {k: v for k, v in j.items() if k != "trusted"} for n, j in data["joint"].items() if n not in trusted}
    return {"calibration": data["calibration"], "joint": trusted, "untrusted": refused}


class Compensator:
    """Feed-forward compensation of the static map, dead band and backlash.

    ``command(name, v)`` turns a wanted joint value ``v`` (rad) into the servo command (rad) that
    settles the joint there: the inverse of the static map, plus ``deadband + backlash/2`` in the
    direction the command is moving (the side the slack must be taken up on). The direction is
    that of the last change larger than :meth:`band` rad, so a command that holds still keeps its
    side, and the small corrections of a settling loop do not throw it across the slack (which
    moves the command by the whole slack width at once).

    Joints missing from the calibration pass through unchanged.
    """

    def __init__(self, calib: dict, *, hysteresis: float | None = 1e-3, slack: bool = True) -> None:
        self.joints = {n: dict(j) for n, j in calib["joint"].items()}
        self.hysteresis = None if hysteresis is None else float(hysteresis)
        self.slack = bool(slack)
        self._last: dict[str, float] = {}
        self._dir: dict[str, float] = {}

    def reset(self) -> None:
        self._last.clear()
        self._dir.clear()

    def band(self, name: str) -> float:
        """How far (rad) a command must move back before the slack is crossed the other way:
        ``hysteresis``, or (None) half the slack's half-width ``(deadband + backlash/2)/2``, at
        least 0.01 rad."""
        if self.hysteresis is not None:
            return self.hysteresis
        j = self.joints.get(name, {})
        return max(0.01, 0.5 * (float(j.get("deadband", 0.0)) + float(j.get("backlash", 0.0)) / 2))

    def direction(self, name: str, v: float) -> float:
        """+1 or −1: the side the joint is approached from; 0 before the first move."""
        last = self._last.get(name)
        if last is None:
            self._last[name] = v
            return self._dir.get(name, 0.0)
        if abs(v - last) > self.band(name):
            self._dir[name] = 1.0 if v > last else -1.0
            self._last[name] = v
        return self._dir.get(name, 0.0)

    def command(self, name: str, v: float, direction: float | None = None) -> float:
        """Servo command (rad) for the wanted joint value ``v`` (rad)."""
        j = self.joints.get(name)
        if j is None:
            return float(v)
        d = self.direction(name, float(v)) if direction is None else float(math.copysign(1.0, direction) if direction else 0.0)
        u = (float(v) - j["offset"]) / j["gain"]
        if self.slack:
            u += d * (j["deadband"] + j["backlash"] / 2)
        return u

    def commands(self, v: dict[str, float]) -> dict[str, float]:
        return {n: self.command(n, q) for n, q in v.items()}

    def joint_of_command(self, name: str, u: float) -> float:
        """Where the static map puts the joint for command ``u`` (rad), the slack centred: what
        a process model should take as the commanded joint value."""
        j = self.joints.get(name)
        return float(u) if j is None else j["offset"] + j["gain"] * float(u)


def compensate(calib: dict, name: str, v: float, direction: float) -> float:
    """Stateless form of :meth:`Compensator.command`: servo command (rad) that settles joint
    ``name`` at ``v`` (rad) when approached from ``direction`` (+1 from below, −1 from above)."""
    return Compensator(calib).command(name, v, direction=direction)


def process_model(calib: dict, name: str, *, pade_order: int = 1):
    """The fitted command → joint response of one joint as a python-control transfer function:
    ``gain · e^(−s·dead_time) / (tau·s + 1)``, the delay as a Padé approximant of ``pade_order``
    (none when dead_time is 0). Linear: dead band and backlash are left to :class:`Compensator`."""
    import control

    j = calib["joint"][name]
    s = control.tf("s")
    g = j["gain"] / (j["tau"] * s + 1)
    if j["dead_time"] > 0 and pade_order > 0:
        num, den = control.pade(j["dead_time"], pade_order)
        g = g * control.tf(num, den)
    return g


def plant_figures(calib: dict, name: str) -> dict[str, float]:
    """What ``controller.plant.ServoPlant.calibrated`` takes for joint ``name`` once its commands go
    through :class:`CompensatedServo`: the compensated servo is an ideal position servo (offset 0,
    gain 1, no slack) with the fitted time constant, dead time and speed (joint side), s and rad/s."""
    j = calib["joint"][name]
    out = {"tau": float(j["tau"]), "dead_time": float(j["dead_time"]), "offset": 0.0, "gain": 1.0,
           "backlash": 0.0, "deadband": 0.0}
    if "max_speed" in j:
        out["max_speed"] = float(j["max_speed"])
    return out


class CompensatedServo:
    """A ``rig.Servo`` seen through its calibration: ``command(v)`` takes the *joint* value wanted
    (rad) and sends the servo the compensated command (:class:`Compensator`); ``read()`` maps the
    encoder (servo rad) through the static map to joint rad. To the loop above it the servo is an
    ideal position servo whose goal is the joint, with the fitted lag and dead time."""

    def __init__(self, servo, name: str, compensator: Compensator) -> None:
        self.servo, self.name, self.compensator = servo, name, compensator
        self.last_command: float | None = None  # servo rad, as sent

    def command(self, q: float) -> None:
        u = self.compensator.command(self.name, float(q))
        self.last_command = u
        self.servo.command(u)

    def read(self) -> float | None:
        v = self.servo.read()
        return None if v is None else self.compensator.joint_of_command(self.name, v)

    def torque(self, on: bool) -> None:
        self.servo.torque(on)

    def close(self) -> None:
        self.servo.close()

    def __getattr__(self, item):  # true_q and the like of a simulated servo
        if item == "servo":
            raise AttributeError(item)
        return getattr(self.servo, item)


def compensated_servos(calib: dict, servos: dict, *, hysteresis: float | None = None) -> dict:
    """``{name: CompensatedServo}`` for the servos the calibration covers; others unchanged.

    ``hysteresis`` (rad): a command must move this far back before the slack is crossed the
    other way; None: per joint half the slack's half-width (:meth:`Compensator.band`). A loop
    that reverses on every small correction throws the servo across the slack each time and
    stops the joint short of a move still under way."""
    comp = Compensator(calib, hysteresis=hysteresis)
    return {n: (CompensatedServo(s, n, comp) if n in calib["joint"] else s) for n, s in servos.items()}
