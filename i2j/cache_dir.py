"""Where i2j keeps what it makes once on the user's machine and reuses at every start.

Two things live there: the exported (ONNX) form of a checkpoint (``i2j.sensor.exported``) and the
controller's gain designs (``controller.design_cache``). The folders, in the order they are tried:
``$I2J_CACHE_DIR`` alone when that is set; else ``.i2j-cache/`` in a folder the entry belongs
beside (a checkpoint's own folder), when there is one; then the user's cache folder
(``$XDG_CACHE_HOME/i2j``, default ``~/.cache/i2j``). Standard library only, so any layer above
``i2j`` may use it without loading the sensor. The tests set ``$I2J_CACHE_DIR`` to a temporary
folder of their session (tests/conftest.py), so they neither read nor write the user's cache.
"""

from __future__ import annotations

import os
from pathlib import Path

CACHE_ENV = "I2J_CACHE_DIR"
BESIDE = ".i2j-cache"


def user_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/i2j`` (default ``~/.cache/i2j``)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "i2j"


def cache_dirs(beside: str | os.PathLike | None = None) -> list[Path]:
    """The folders an entry is looked for (and written) in, in order: ``[$I2J_CACHE_DIR]`` when it is
    set; else ``[beside/.i2j-cache, user cache]`` (``beside`` a folder, or None for the user cache alone)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return [Path(env)]
    return ([Path(beside).resolve() / BESIDE] if beside is not None else []) + [user_cache_dir()]
