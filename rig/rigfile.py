"""The rig file (TOML): the contract between docs, tests and users about what a rig is.

Example (see DESIGN.md)::

    [camera]
    source = 0                 # device index, video file path, or "sim"
    width = 1080
    height = 720
    fps = 30

    [[joint]]
    name = "b"
    servo = "dynamixel"        # or "sim"
    port = "/dev/ttyUSB0"
    id = 1
    model = "ax-12a"           # ax-12a (Protocol 1.0) | xl430 | xm430 (Protocol 2.0)
    baudrate = 1000000
    rad_per_tick = 0.005113    # joint radians per servo tick (gear and spool included)
    zero_tick = 512            # servo tick at q = 0
    min = -5.2                 # joint limits, rad
    max = 5.2

    [gripper]                  # optional
    port = "/dev/ttyACM0"

A simulated joint (``servo = "sim"``) takes its hidden imperfections in the same table
(``SIM_KEYS``); so does a hardware-in-the-loop joint (``servo = "emulated"``: the simulated joint
behind the project's Dynamixel emulator, driven through the real driver and SDK). An optional
``[rig]`` table holds ``on_stop = "torque_off"`` (default: every servo limp when a command ends or
is stopped) or ``"hold"`` (the servos keep holding their last goal). Unknown keys are errors, not ignored. ``load_rig("sim")`` gives the built-in
simulated rig with its documented defaults (``rig.sim.default_rig``); it lives in ``rig.load``,
so that this module, which ``rig.sim`` builds its rig from, imports nothing of ``rig.sim``.
"""

from __future__ import annotations

import math
import os
try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from rig.errors import RigFileError

SERVO_KINDS = ("dynamixel", "sim", "emulated")
# What a rig does with its servos when a command ends or is stopped (``[rig] on_stop``).
ON_STOP = ("torque_off", "hold")
SERVO_MODELS = ("ax-12a", "xl430", "xm430")
# Per model: servo radians per tick and the centre tick, the defaults of rad_per_tick / zero_tick.
MODEL_TICKS = {
    "ax-12a": (0.005113, 512),   # 1024 steps over 300° in joint mode (DESIGN.md's figure)
    "xl430": (2 * math.pi / 4096, 2048),
    "xm430": (2 * math.pi / 4096, 2048),
}

# Hidden imperfections of a simulated joint, with their defaults (an ideal servo) and units.
SIM_KEYS: dict[str, tuple[float, str]] = {
    "offset": (0.0, "rad: joint value at command 0"),
    "gain": (1.0, "joint rad per commanded rad"),
    "backlash": (0.0, "rad: width of the backlash band (tendon slack)"),
    "deadband": (0.0, "rad: commands closer than this to the position do not move the servo"),
    "tau": (0.05, "s: first-order time constant"),
    "max_speed": (6.2, "rad/s: speed limit (AX-12A about 6.2 rad/s unloaded)"),
    "dead_time": (0.0, "s: transport delay from command to motion"),
    "drop": (0.0, "probability that one servo reply is lost (fault injection; 0 <= drop < 1)"),
}


@dataclass
class CameraConfig:
    """Where frames come from: a device index, a video file, or ``"sim"``; size in px, rate in Hz."""

    source: int | str = "sim"
    width: int = 1080
    height: int = 720
    fps: float = 30.0


@dataclass
class JointConfig:
    """One named joint and the servo that drives it.

    ``rad_per_tick`` (joint rad per servo tick) and ``zero_tick`` (tick at q = 0) map servo
    ticks to joint radians; ``min``/``max`` are the joint limits in rad. ``sim`` holds the
    hidden imperfections of a simulated joint (keys of ``SIM_KEYS``).
    """

    name: str
    servo: str = "sim"
    port: str = ""
    id: int = 1
    model: str = "ax-12a"
    baudrate: int = 1_000_000
    rad_per_tick: float = 0.005113
    zero_tick: int = 512
    min: float = -5.2
    max: float = 5.2
    sim: dict[str, float] = field(default_factory=dict)

    def sim_value(self, key: str) -> float:
        return float(self.sim.get(key, SIM_KEYS[key][0]))


@dataclass
class GripperConfig:
    """The supportive arm's pneumatic gripper behind a serial line."""

    port: str
    baudrate: int = 115200


@dataclass
class RigConfig:
    camera: CameraConfig
    joints: list[JointConfig]
    gripper: GripperConfig | None = None
    path: str = "sim"
    on_stop: str = "torque_off"

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    def joint(self, name: str) -> JointConfig:
        for j in self.joints:
            if j.name == name:
                return j
        raise RigFileError(f"rig {self.path} has no joint {name!r}; its joints are {self.joint_names}")

    @property
    def is_sim(self) -> bool:
        return self.camera.source == "sim" and all(j.servo == "sim" for j in self.joints)

    @property
    def is_hil(self) -> bool:
        """Any joint emulated (hardware in the loop): faults can be injected (``--inject``)."""
        return any(j.servo == "emulated" for j in self.joints)


def _check_keys(where: str, table: dict, allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise RigFileError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def _typed(where: str, key: str, value: Any, kind: type | tuple) -> Any:
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(value, bool) or not isinstance(value, kind):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise RigFileError(f"{where}: {key} = {value!r} must be {names}")
    if isinstance(value, float) and not math.isfinite(value):
        raise RigFileError(f"{where}: {key} = {value!r} must be finite")
    return value


def _table(where: str, key: str, value: Any, example: str) -> dict:
    """``value`` if it is a TOML table; else a ``RigFileError`` naming the key and what goes there."""
    if not isinstance(value, dict):
        raise RigFileError(f"{where}: {key} = {value!r} must be a table ({example})")
    return value


def _camera(where: str, t: dict) -> CameraConfig:
    spec = {f.name: f for f in fields(CameraConfig)}
    _check_keys(where, t, set(spec))
    cam = CameraConfig()
    if "source" in t:
        cam.source = _typed(where, "source", t["source"], (int, str))
    for k, kind in (("width", int), ("height", int), ("fps", float)):
        if k in t:
            setattr(cam, k, _typed(where, k, t[k], kind))
            if getattr(cam, k) <= 0:
                raise RigFileError(f"{where}: {k} = {t[k]} must be positive")
    return cam


def _joint(where: str, t: dict, base: Path | None) -> JointConfig:
    common = {f.name for f in fields(JointConfig)} - {"sim"}
    _check_keys(where, t, common | set(SIM_KEYS))
    if "name" not in t:
        raise RigFileError(f"{where}: every [[joint]] needs a name")
    j = JointConfig(name=_typed(where, "name", t["name"], str))
    where = f"{where} (joint {j.name!r})"
    j.servo = _typed(where, "servo", t.get("servo", "sim"), str)
    if j.servo not in SERVO_KINDS:
        raise RigFileError(f"{where}: servo = {j.servo!r}; choose one of {SERVO_KINDS}")
    for k, kind in (("port", str), ("model", str), ("id", int), ("baudrate", int), ("zero_tick", int),
                    ("rad_per_tick", float), ("min", float), ("max", float)):
        if k in t:
            setattr(j, k, _typed(where, k, t[k], kind))
    if j.model not in SERVO_MODELS:
        raise RigFileError(f"{where}: model = {j.model!r}; choose one of {SERVO_MODELS}")
    # Unset tick scale and zero follow the model's encoder (the servo alone, no gear or spool):
    # an X-series turn is 4096 ticks with its centre at 2048, not the AX-12A's 1024 over 300°.
    tick_rad, tick_zero = MODEL_TICKS[j.model]
    if "rad_per_tick" not in t:
        j.rad_per_tick = tick_rad
    if "zero_tick" not in t:
        j.zero_tick = tick_zero
    if not 0 <= j.id <= 252:
        raise RigFileError(f"{where}: id = {j.id} is outside the Dynamixel range 0..252")
    if j.rad_per_tick == 0:
        raise RigFileError(f"{where}: rad_per_tick must not be 0")
    if j.baudrate <= 0:
        raise RigFileError(f"{where}: baudrate = {j.baudrate} must be positive")
    if not j.min < j.max:
        raise RigFileError(f"{where}: min = {j.min} must be below max = {j.max}")
    if j.servo == "dynamixel" and not j.port:
        raise RigFileError(f"{where}: a Dynamixel joint needs port = \"/dev/ttyUSB0\" (or where the adapter is)")
    sim_given = {k: t[k] for k in SIM_KEYS if k in t}
    if sim_given and j.servo == "dynamixel":
        raise RigFileError(f"{where}: {sorted(sim_given)} describe a simulated servo; they need servo = \"sim\" "
                           "or \"emulated\"")
    for k, v in sim_given.items():
        v = _typed(where, k, v, float)
        if k in ("backlash", "deadband", "dead_time") and v < 0:
            raise RigFileError(f"{where}: {k} = {v} must be ≥ 0 ({SIM_KEYS[k][1]})")
        if k in ("tau", "max_speed") and v <= 0:
            raise RigFileError(f"{where}: {k} = {v} must be > 0 ({SIM_KEYS[k][1]})")
        if k == "drop" and not 0 <= v < 1:
            raise RigFileError(f"{where}: drop = {v} must be in [0, 1) ({SIM_KEYS[k][1]})")
        if k == "gain" and v == 0:
            raise RigFileError(f"{where}: gain must not be 0")
        j.sim[k] = v
    return j


def parse_rig(data: dict, path: str = "<rig>") -> RigConfig:
    """Validate a rig file already parsed from TOML."""
    base = Path(path).parent if path not in ("<rig>", "sim") else None
    _check_keys(path, data, {"camera", "joint", "gripper", "rig"})
    rig_t = data.get("rig", {})
    if not isinstance(rig_t, dict):
        raise RigFileError(f"{path}: rig must be a table ([rig] with on_stop = \"torque_off\" or \"hold\")")
    _check_keys(f"{path} [rig]", rig_t, {"on_stop"})
    on_stop = rig_t.get("on_stop", "torque_off")
    if on_stop not in ON_STOP:
        raise RigFileError(f"{path} [rig]: on_stop = {on_stop!r}; choose one of {ON_STOP}")
    cam = _camera(f"{path} [camera]", _table(path, "camera", data.get("camera", {}), '[camera] with source = "sim"'))
    if isinstance(cam.source, str) and cam.source not in ("sim",) and base is not None and not cam.source.isdigit():
        p = Path(cam.source)
        cam.source = str(p if p.is_absolute() else (base / p))
    joints_t = data.get("joint", [])
    if not isinstance(joints_t, list) or not joints_t:
        raise RigFileError(f"{path}: needs at least one [[joint]] table" + ("" if isinstance(joints_t, list) else
                           f"; joint = {joints_t!r} is not an array of tables"))
    joints = [_joint(f"{path} [[joint]] #{i + 1}", _table(path, f"joint #{i + 1}", t, '[[joint]] with name = "b"'),
                     base) for i, t in enumerate(joints_t)]
    names = [j.name for j in joints]
    if len(set(names)) != len(names):
        raise RigFileError(f"{path}: joint names repeat: {names}")
    grip = None
    if "gripper" in data:
        g = _table(path, "gripper", data["gripper"], '[gripper] with port = "/dev/ttyACM0"')
        _check_keys(f"{path} [gripper]", g, {"port", "baudrate"})
        if "port" not in g:
            raise RigFileError(f"{path} [gripper]: needs port = \"/dev/ttyACM0\" (or where the Arduino is)")
        grip = GripperConfig(port=_typed(f"{path} [gripper]", "port", g["port"], str),
                             baudrate=_typed(f"{path} [gripper]", "baudrate", g.get("baudrate", 115200), int))
    return RigConfig(camera=cam, joints=joints, gripper=grip, path=path, on_stop=on_stop)


def read_toml(path: str | os.PathLike, what: str, missing_hint: str, error: type[Exception]) -> dict:
    """Parse a TOML file; a missing or malformed one raises ``error`` naming ``what`` and the path."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise error(f"{what} {p} does not exist; {missing_hint}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise error(f"{what} {p} is not valid TOML: {e}") from None

