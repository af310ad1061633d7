"""``load_rig``: a rig file, or a built-in rig: ``"sim"`` (simulated) or ``"hil"`` (hardware in the loop).

Kept apart from ``rig.rigfile`` (the rig file's format and its config dataclasses), which
``rig.sim`` builds its default rig from: this module sits above both.
"""

from __future__ import annotations

import os
from pathlib import Path

from rig.errors import RigFileError
from rig.rigfile import RigConfig, parse_rig, read_toml


def load_rig(source: str | os.PathLike) -> RigConfig:
    """Load a rig file, or a built-in rig: ``"sim"`` (``rig.sim.default_rig``), ``"hil"``
    (``rig.sim.hil.hil_rig``: every joint emulated behind the real driver)."""
    if str(source) == "sim":
        from rig.sim import default_rig

        return default_rig()
    if str(source) == "hil":
        from rig.sim.hil import hil_rig

        return hil_rig()
    p = Path(source)
    data = read_toml(p, "rig file", "pass --rig sim for the simulated rig (--rig hil: emulated servos), or write one "
                     "(see the rig-file section of the README)", RigFileError)
    return parse_rig(data, str(p))
