"""Gain designs kept from one start to the next, so a start on a known plant imports no python-control.

:func:`cached_design_pid` is ``design.design_pid`` with a cache: an entry is keyed by the SHA-256 of every
input of the design — the plant's fields, ``dt``, the loop delay, the gains given, the margins
asked (targets and bounds, defaults included) — and of the design code's version (the bytes of
``controller/design.py`` and ``controller/plant.py``, and the versions of python-control and
numpy). A cold cache designs with python-control (and checks the margins on the discrete loop) and
stores the result; a warm one reads the figures back (gains, margins, crossovers, closed-loop
poles) and checks them against the bounds again. A refused design is not stored.

Entries are ``design-<sha256[:16]>.json`` in the first writable folder of ``i2j.cache_dir``'s
``cache_dirs()`` (``$I2J_CACHE_DIR``, else the user's cache folder), written by a rename so an
entry is whole or absent: ``format`` "i2j-design", ``format_version``, ``key``, ``inputs`` (the
keyed inputs, readable) and ``design`` (the figures; poles as [re, im] pairs). An entry that cannot
be read or does not match its key is ignored and made again; a cache that cannot be written
leaves the design as it is (the next start designs again). A folder keeps the newest
:data:`MAX_ENTRIES` entries by modification time (an entry read back is touched, so the ones in
use stay): writing a new one removes the oldest beyond that.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import json
import os
import tempfile
from dataclasses import asdict
from importlib import metadata
from pathlib import Path

import numpy as np

from controller import design as design_mod
from controller import plant as plant_mod
from controller.design import Design, design_pid
from controller.plant import ServoPlant
from i2j.cache_dir import cache_dirs

FORMAT = "i2j-design"
FORMAT_VERSION = 1
#: design entries a cache folder keeps (about 1 KB each): the newest by modification time
MAX_ENTRIES = 256
#: the figures of a design an entry holds (besides its poles)
FIGURES = ("kp", "ki", "kd", "tf", "dt", "loop_delay", "gm_db", "pm_deg", "wcg", "wcp")


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """SHA-256 of the design code (``design.py``, ``plant.py``) and the python-control and numpy versions."""
    h = hashlib.sha256()
    for mod in (design_mod, plant_mod):
        h.update(Path(mod.__file__).read_bytes())
    try:
        control_version = metadata.version("control")
    except metadata.PackageNotFoundError:
        control_version = "absent"
    h.update(f"control {control_version} numpy {np.__version__}".encode())
    return h.hexdigest()


def inputs_of(plant: ServoPlant, dt: float, loop_delay: float, gains: dict) -> dict:
    """Every input of ``design_pid(plant, dt, loop_delay, **gains)``, its defaults filled in, as JSON-ready values."""
    params = inspect.signature(design_pid).parameters
    unknown = sorted(k for k in gains if k not in params or k in ("plant", "dt", "loop_delay"))
    if unknown:
        raise TypeError(f"design_pid has no setting {unknown}")
    asked = {k: gains.get(k, p.default) for k, p in params.items() if k not in ("plant", "dt", "loop_delay")}
    return {"plant": asdict(plant), "dt": float(dt), "loop_delay": float(loop_delay),
            "settings": {k: (None if v is None else float(v)) for k, v in asked.items()}, "code": code_version()}


def key_of(inputs: dict) -> str:
    """The SHA-256 of the inputs (JSON, keys sorted; floats written exactly)."""
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()


def cached_design_pid(plant: ServoPlant, dt: float = 1 / 30, loop_delay: float = 0.05, **gains) -> Design:
    """``design_pid(plant, dt, loop_delay, **gains)``, read from the cache where an entry of exactly
    these inputs is, else designed with python-control and stored (module docstring). Raises
    ``design.DesignError`` as ``design_pid`` does."""
    inputs = inputs_of(plant, dt, loop_delay, gains)
    key = key_of(inputs)
    name = f"design-{key[:16]}.json"
    for d in cache_dirs():
        found = _read(d / name, key, inputs, plant)
        if found is not None:
            _touch(d / name)
            return found.check(inputs["settings"]["pm_min"], inputs["settings"]["gm_min_db"])
    fresh = design_pid(plant, dt, loop_delay, **gains)
    _write(name, {"format": FORMAT, "format_version": FORMAT_VERSION, "key": key, "inputs": inputs,
                  "design": figures(fresh)})
    return fresh


def figures(d: Design) -> dict:
    """The figures an entry keeps of a design (JSON-ready; inf and nan as Python's json writes them)."""
    return {**{k: float(getattr(d, k)) for k in FIGURES},
            "poles": [[float(p.real), float(p.imag)] for p in np.asarray(d.closed_loop_poles, dtype=complex)]}


def _read(path: Path, key: str, inputs: dict, plant: ServoPlant) -> Design | None:
    """The design of the entry at ``path``, or None where there is none or it is not this key's."""
    try:
        entry = json.loads(path.read_text())
        if (entry.get("format"), entry.get("format_version"), entry.get("key"), entry.get("inputs")) != \
                (FORMAT, FORMAT_VERSION, key, inputs):
            return None
        fig = entry["design"]
        poles = np.array([complex(re, im) for re, im in fig["poles"]], dtype=complex)
        return Design(joint=plant.name, **{k: float(fig[k]) for k in FIGURES}, closed_loop_poles=poles,
                      servo=plant, extra_delay=float(inputs["loop_delay"]))
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None


def _write(name: str, entry: dict) -> None:
    """Write ``entry`` as ``name`` into the first writable cache folder (by a rename); none: skipped."""
    for d in cache_dirs():
        try:
            d.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=d)
            try:
                with os.fdopen(fd, "w") as f:
                    json.dump(entry, f)
                os.chmod(tmp, 0o644)
                os.replace(tmp, d / name)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
            _prune(d, name)
            return
        except OSError:
            continue


def _touch(path: Path) -> None:
    """Mark the entry at ``path`` as used now (its modification time), where the folder allows."""
    try:
        os.utime(path)
    except OSError:
        pass  # a read-only cache: it is read, not pruned by this process


def _prune(d: Path, keep: str) -> None:
    """Remove the oldest design entries of folder ``d`` (by modification time) beyond the newest
    :data:`MAX_ENTRIES`; ``keep`` (the entry just written) stays. Other files are left alone."""
    entries = []
    for p in d.glob("design-*.json"):
        try:
            entries.append((p.stat().st_mtime_ns, p.name, p))
        except OSError:
            continue  # removed meanwhile (another process pruning)
    entries.sort(reverse=True)
    for _t, _n, p in [e for e in entries if e[1] != keep][max(0, MAX_ENTRIES - 1):]:
        try:
            p.unlink()
        except OSError:
            pass
