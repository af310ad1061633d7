"""Dynamixel control tables by name: AX-12A (Protocol 1.0) beside XL430/XM430 (Protocol 2.0).

Code asks for ``"goal_position"``, never for address 30 or 116. Each register is
``Register(address, size_bytes, area, signed)``; ``area`` is ``"eeprom"`` (writable with torque off
only), ``"ram"`` (read and write) or ``"ro"`` (read only). Sources: the ROBOTIS e-Manual control
tables of the AX-12A, XL430-W250 and XM430-W350/W210.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple


class Register(NamedTuple):
    address: int
    size: int           # bytes: 1, 2 or 4
    area: str           # "eeprom" | "ram" | "ro"
    signed: bool = False


# --- AX-12A, Protocol 1.0 ------------------------------------------------------------------------
AX12A_TABLE: dict[str, Register] = {
    "model_number": Register(0, 2, "ro"),
    "firmware_version": Register(2, 1, "ro"),
    "id": Register(3, 1, "eeprom"),
    "baud_rate": Register(4, 1, "eeprom"),
    "return_delay_time": Register(5, 1, "eeprom"),
    "cw_angle_limit": Register(6, 2, "eeprom"),
    "ccw_angle_limit": Register(8, 2, "eeprom"),
    "temperature_limit": Register(11, 1, "eeprom"),
    "min_voltage_limit": Register(12, 1, "eeprom"),
    "max_voltage_limit": Register(13, 1, "eeprom"),
    "max_torque": Register(14, 2, "eeprom"),
    "status_return_level": Register(16, 1, "eeprom"),
    "alarm_led": Register(17, 1, "eeprom"),
    "shutdown": Register(18, 1, "eeprom"),
    "torque_enable": Register(24, 1, "ram"),
    "led": Register(25, 1, "ram"),
    "cw_compliance_margin": Register(26, 1, "ram"),
    "ccw_compliance_margin": Register(27, 1, "ram"),
    "cw_compliance_slope": Register(28, 1, "ram"),
    "ccw_compliance_slope": Register(29, 1, "ram"),
    "goal_position": Register(30, 2, "ram"),
    "moving_speed": Register(32, 2, "ram"),
    "torque_limit": Register(34, 2, "ram"),
    "present_position": Register(36, 2, "ro"),
    "present_speed": Register(38, 2, "ro"),     # bit 10 = direction (CW), bits 0-9 magnitude
    "present_load": Register(40, 2, "ro"),      # bit 10 = direction
    "present_voltage": Register(42, 1, "ro"),   # 0.1 V
    "present_temperature": Register(43, 1, "ro"),
    "registered": Register(44, 1, "ro"),
    "moving": Register(46, 1, "ro"),
    "lock": Register(47, 1, "ram"),
    "punch": Register(48, 2, "ram"),
}

# --- X-series (XL430-W250, XM430-W350/W210), Protocol 2.0 -----------------------------------------
X_TABLE: dict[str, Register] = {
    "model_number": Register(0, 2, "ro"),
    "model_information": Register(2, 4, "ro"),
    "firmware_version": Register(6, 1, "ro"),
    "id": Register(7, 1, "eeprom"),
    "baud_rate": Register(8, 1, "eeprom"),
    "return_delay_time": Register(9, 1, "eeprom"),
    "drive_mode": Register(10, 1, "eeprom"),
    "operating_mode": Register(11, 1, "eeprom"),
    "secondary_id": Register(12, 1, "eeprom"),
    "protocol_type": Register(13, 1, "eeprom"),
    "homing_offset": Register(20, 4, "eeprom", True),
    "moving_threshold": Register(24, 4, "eeprom"),
    "temperature_limit": Register(31, 1, "eeprom"),
    "max_voltage_limit": Register(32, 2, "eeprom"),
    "min_voltage_limit": Register(34, 2, "eeprom"),
    "pwm_limit": Register(36, 2, "eeprom"),
    "velocity_limit": Register(44, 4, "eeprom"),
    "max_position_limit": Register(48, 4, "eeprom"),
    "min_position_limit": Register(52, 4, "eeprom"),
    "shutdown": Register(63, 1, "eeprom"),
    "torque_enable": Register(64, 1, "ram"),
    "led": Register(65, 1, "ram"),
    "status_return_level": Register(68, 1, "ram"),
    "registered_instruction": Register(69, 1, "ro"),
    "hardware_error_status": Register(70, 1, "ro"),
    "velocity_i_gain": Register(76, 2, "ram"),
    "velocity_p_gain": Register(78, 2, "ram"),
    "position_d_gain": Register(80, 2, "ram"),
    "position_i_gain": Register(82, 2, "ram"),
    "position_p_gain": Register(84, 2, "ram"),
    "bus_watchdog": Register(98, 1, "ram"),
    "goal_pwm": Register(100, 2, "ram", True),
    "goal_velocity": Register(104, 4, "ram", True),
    "profile_acceleration": Register(108, 4, "ram"),
    "profile_velocity": Register(112, 4, "ram"),
    "goal_position": Register(116, 4, "ram", True),
    "realtime_tick": Register(120, 2, "ro"),
    "moving": Register(122, 1, "ro"),
    "moving_status": Register(123, 1, "ro"),
    "present_pwm": Register(124, 2, "ro", True),
    "present_load": Register(126, 2, "ro", True),   # XM430: present_current at the same address
    "present_velocity": Register(128, 4, "ro", True),
    "present_position": Register(132, 4, "ro", True),
    "velocity_trajectory": Register(136, 4, "ro", True),
    "position_trajectory": Register(140, 4, "ro", True),
    "present_input_voltage": Register(144, 2, "ro"),
    "present_temperature": Register(146, 1, "ro"),
}

# X-series operating modes (register operating_mode).
X_MODE_VELOCITY = 1
X_MODE_POSITION = 3
X_MODE_EXTENDED_POSITION = 4

# Protocol 1.0 status error bits (AX-12A) and Protocol 2.0 hardware_error_status bits, by name.
P1_ERROR_BITS = {1: "input voltage", 2: "angle limit", 4: "overheating", 8: "range", 16: "checksum",
                 32: "overload", 64: "instruction"}
X_HARDWARE_ERROR_BITS = {1: "input voltage", 4: "overheating", 8: "motor encoder", 16: "electrical shock",
                         32: "overload"}
P2_ALERT = 0x80


@dataclass(frozen=True)
class ModelSpec:
    """What the driver needs to know about one servo model.

    ``ticks_per_rev`` is encoder ticks per output-shaft turn; ``rad_per_tick`` the native resolution;
    ``tick_range`` the goal range in the default position mode (AX-12A joint mode: 0..1023 over 300°;
    X-series extended position: ±256 turns). ``max_speed`` is the unloaded top speed, rad/s;
    ``speed_unit`` rad/s per unit of the moving_speed / profile_velocity register.
    """

    name: str
    protocol: float
    model_numbers: tuple[int, ...]
    table: dict[str, Register]
    ticks_per_rev: float
    tick_range: tuple[int, int]
    max_speed: float
    speed_unit: float

    @property
    def rad_per_tick(self) -> float:
        return 2 * math.pi / self.ticks_per_rev

    def register(self, name: str) -> Register:
        try:
            return self.table[name]
        except KeyError:
            raise KeyError(f"{self.name} has no register {name!r}; it has {sorted(self.table)}") from None


_RPM = 2 * math.pi / 60
MODELS: dict[str, ModelSpec] = {
    "ax-12a": ModelSpec("ax-12a", 1.0, (12,), AX12A_TABLE, ticks_per_rev=1024 * 360 / 300,
                        tick_range=(0, 1023), max_speed=59 * _RPM, speed_unit=0.111 * _RPM),
    "xl430": ModelSpec("xl430", 2.0, (1060, 1090), X_TABLE, ticks_per_rev=4096,
                       tick_range=(-1_048_575, 1_048_575), max_speed=57 * _RPM, speed_unit=0.229 * _RPM),
    "xm430": ModelSpec("xm430", 2.0, (1020, 1030), X_TABLE, ticks_per_rev=4096,
                       tick_range=(-1_048_575, 1_048_575), max_speed=46 * _RPM, speed_unit=0.229 * _RPM),
}


def model_spec(model: str) -> ModelSpec:
    try:
        return MODELS[model]
    except KeyError:
        raise KeyError(f"servo model {model!r} is not known; choose one of {sorted(MODELS)}") from None


def model_name(model_number: int) -> str | None:
    """The model name for a model number read from a servo, or None if it is not one we drive."""
    for spec in MODELS.values():
        if model_number in spec.model_numbers:
            return spec.name
    return None


def decode(reg: Register, raw: int) -> int:
    """A register's unsigned raw value as the integer it means (two's complement where signed)."""
    if reg.signed and raw >= 1 << (8 * reg.size - 1):
        return raw - (1 << (8 * reg.size))
    return raw


def encode(reg: Register, value: int) -> int:
    """An integer as the register's unsigned raw value; ValueError if it does not fit."""
    bits = 8 * reg.size
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if reg.signed else (0, (1 << bits) - 1)
    if not lo <= value <= hi:
        raise ValueError(f"value {value} does not fit the {reg.size}-byte register at {reg.address} ({lo}..{hi})")
    return value & ((1 << bits) - 1)
