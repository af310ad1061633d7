"""``load_rig``: a rig file, or the built-in simulated rig for ``"sim"``.

Kept apart from ``rig.rigfile`` (the rig file's format and its config dataclasses), which
``rig.sim`` builds its default rig from: this module sits above both.
"""

from __future__ import annotations

import os
from pathlib import Path

from rig.errors import RigFileError
from rig.rigfile import RigConfig, parse_rig, read_toml


def load_rig(source: str | os.PathLike) -> RigConfig:
    """Load a rig file, or the built-in simulated rig for ``"sim"``."""
    if str(source) == "sim":
        from rig.sim import default_rig

        return default_rig()
    p = Path(source)
    data = read_toml(p, "rig file", "pass --rig sim for the simulated rig, or write one "
                     "(see the rig-file section of the README)", RigFileError)
    return parse_rig(data, str(p))
