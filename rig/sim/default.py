"""The built-in simulated rig (``--rig sim``): joints ``a`` and ``b``, a simulated camera.

Joint limits cover the real labels of the paper's photographs: ``a`` held at one of five set-points
between 9.51 and 11.07 rad (:data:`rig.sim.arm.A_SETPOINTS`), ``b`` drawn in about ±5.24 rad
(±300°). The servos carry small, non-zero hidden imperfections (keys of ``rig.rigfile.SIM_KEYS``)
so that calibration has something to find:

    joint  offset   gain    backlash  deadband  tau     max_speed  dead_time
    a      -0.02    1.004   0.02      0.006     0.08 s  6.2 rad/s  0.01 s
    b      +0.03    0.98    0.04      0.006     0.06 s  6.2 rad/s  0.01 s

(offset, backlash, deadband in rad; the true joint value is offset + gain · motor position, see
:mod:`rig.sim.servo`). Encoder resolution: the AX-12A's 300°/1024 = 0.005113 rad per tick.
The camera: ``source = "sim"``, 480×330 px, 30 fps.
"""

from __future__ import annotations

import copy

from rig.rigfile import CameraConfig, JointConfig, RigConfig

DEFAULT_IMPERFECTIONS: dict[str, dict[str, float]] = {
    "a": {"offset": -0.02, "gain": 1.004, "backlash": 0.02, "deadband": 0.006, "tau": 0.08, "max_speed": 6.2,
          "dead_time": 0.01},
    "b": {"offset": 0.03, "gain": 0.98, "backlash": 0.04, "deadband": 0.006, "tau": 0.06, "max_speed": 6.2,
          "dead_time": 0.01},
}
LIMITS = {"a": (9.4, 11.2), "b": (-5.24, 5.24)}


def default_rig() -> RigConfig:
    """A fresh copy of the built-in simulated rig (see the module docstring for its values)."""
    joints = [
        JointConfig(name=name, servo="sim", id=k + 1, model="ax-12a", rad_per_tick=0.005113, zero_tick=512,
                    min=LIMITS[name][0], max=LIMITS[name][1], sim=copy.deepcopy(DEFAULT_IMPERFECTIONS[name]))
        for k, name in enumerate(("a", "b"))
    ]
    return RigConfig(camera=CameraConfig(source="sim", width=480, height=330, fps=30.0), joints=joints, path="sim")
