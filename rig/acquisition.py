"""Data-set acquisition: the paper's protocol, on any rig (simulated or real).

The protocol, per sample: draw a random target for every joint, command it, wait for the servos
to settle, capture one frame, and store the image labelled with the *commanded* joint values
(the label, as the paper stores it) and, on a simulated rig, the *true* ones. The gripper is
switched on first (it holds the operative arm). It is written against :class:`rig.Camera` and
:class:`rig.Servo` only, so ``i2j dataset simulate`` and ``i2j dataset acquire`` run the same code.

Resumable: targets are a function of (seed, sample index), so a run that was killed and started
again with the same seed continues the same sequence; :class:`rig.DatasetWriter` keeps every
stored sample and loses at most the one in flight. Times ``t`` are the frames' clock times; a
resumed run continues after the last stored time (simulated time restarts with the process).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from rig.dataset import DatasetWriter
from rig.errors import DatasetError, HardwareError, RigFileError, ServoError
from rig.rigfile import RigConfig

Targets = Callable[[int], dict[str, float]]


def random_targets(cfg: RigConfig, seed: int = 0, setpoints: Mapping[str, Sequence[float]] | None = None) -> Targets:
    """Targets of sample i: each joint uniform in its [min, max] (rad), or one of its ``setpoints``.

    The draw depends on (seed, i) only, so a resumed acquisition repeats the same targets.
    """
    setpoints = {k: [float(x) for x in v] for k, v in (setpoints or {}).items()}
    for name, pts in setpoints.items():
        j = cfg.joint(name)
        bad = [x for x in pts if not j.min <= x <= j.max]
        if not pts or bad:
            raise RigFileError(f"set-points of joint {name!r} must be a non-empty list inside its limits "
                               f"[{j.min}, {j.max}] rad; outside: {bad}")

    def target(i: int) -> dict[str, float]:
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(i)])
        q = {}
        for j in cfg.joints:
            u = rng.random()
            pts = setpoints.get(j.name)
            q[j.name] = pts[min(len(pts) - 1, int(u * len(pts)))] if pts else j.min + u * (j.max - j.min)
        return q

    return target


def settle(rig, *, min_wait: float = 0.3, window: float = 0.2, poll: float = 0.02, timeout: float = 5.0,
           blind_wait: float = 1.5) -> float:
    """Wait until every servo's encoder has moved less than one tick over ``window`` s (at least
    ``min_wait`` s, at most ``timeout`` s); without encoders wait ``blind_wait`` s. Returns the wait, s.

    A dropped reply during the wait is tried again at the next poll; a servo that stays silent
    for the whole wait raises :class:`rig.errors.ServoError`.
    """
    clock = rig.clock
    t0 = clock.now()
    steps = {n: abs(rig.cfg.joint(n).rad_per_tick) for n in rig.servos}
    history: list[tuple[float, dict[str, float]]] = []
    blind = False
    silent: dict[str, ServoError] = {}
    while True:
        now = clock.now()
        reading: dict[str, float] = {}
        for name, s in rig.servos.items():
            try:
                v = s.read()
            except ServoError as e:
                silent[name] = e
                continue
            silent.pop(name, None)
            if v is None:
                blind = True
            else:
                reading[name] = v
        elapsed = now - t0
        if blind and elapsed >= blind_wait:
            return elapsed
        if len(reading) == len(rig.servos):
            history.append((now, reading))
            # Keep the newest sample at least ``window`` old as the first one: in real time no poll
            # lands exactly ``window`` before now, so cutting at now - window would never span it.
            while len(history) > 1 and history[1][0] <= now - window + 1e-9:
                history.pop(0)
            if elapsed >= min_wait and history[0][0] <= now - window + 1e-9:
                if all(max(r[n] for _, r in history) - min(r[n] for _, r in history) <= steps[n] + 1e-12
                       for n in rig.servos):
                    return elapsed
        if elapsed >= timeout:
            if silent:
                name, e = next(iter(silent.items()))
                raise ServoError(f"joint {name!r} stayed silent while settling for {timeout} s: {e}")
            return elapsed   # still creeping: take the picture anyway, as a fixed-wait protocol would
        clock.sleep(poll)


def _gripper_on(gripper) -> None:
    for name in ("grip", "on", "close_jaws"):
        fn = getattr(gripper, name, None)
        if callable(fn):
            fn()
            return
    raise HardwareError(f"the gripper {gripper!r} offers none of grip()/on(): cannot switch it on")


def acquire(rig, out: str | Path, n: int, *, seed: int = 0, targets: Targets | None = None,
            meta: Mapping | None = None, progress: bool = True, fsync: bool = True,
            settle_kw: Mapping | None = None) -> dict:
    """Acquire samples into the data set ``out`` until it holds ``n`` (resumes one that holds fewer).

    Args:
        rig: an open :class:`rig.assembly.Rig`.
        out: data-set folder (created, or resumed).
        n: the number of samples the data set should hold.
        seed: seeds the targets (with :func:`random_targets` when ``targets`` is None).
        targets: sample index → ``{joint: rad}`` (must be inside the limits).
        meta: extra entries for ``meta.json``.
        progress: a tqdm progress bar on stderr.
    Returns:
        ``{"out", "count", "new", "joints", "settle_s_mean"}``.
    """
    if n < 0:
        raise DatasetError(f"--n {n}: the number of samples must be ≥ 0")
    targets = targets or random_targets(rig.cfg, seed)
    writer = DatasetWriter(out, rig.joints, meta, fsync=fsync)
    bar = None
    try:
        start = len(writer)
        t_base = 0.0
        if start:
            from rig.dataset import Dataset

            ts = Dataset(out, check_images=False).times()
            ts = ts[np.isfinite(ts)]
            t_base = float(ts.max()) + 1.0 if len(ts) else 0.0
        if progress and start < n:
            from tqdm import tqdm

            bar = tqdm(total=n, initial=start, file=sys.stderr, unit="img", desc=f"acquire {Path(out).name}")
        if rig.gripper is not None and start < n:
            _gripper_on(rig.gripper)
        waits = []
        for i in range(start, n):
            q = targets(i)
            for name, s in rig.servos.items():
                s.command(q[name])
            waits.append(settle(rig, **dict(settle_kw or {})))
            frame = rig.camera.read()
            truth = rig.truth()
            writer.append(frame.image, q, truth, t_base + frame.t)
            if bar is not None:
                bar.update(1)
        return {"out": str(out), "count": len(writer), "new": len(writer) - start, "joints": list(rig.joints),
                "settle_s_mean": float(np.mean(waits)) if waits else math.nan}
    finally:
        if bar is not None:  # also on a servo or camera error, so the error line is not drawn into the bar
            bar.close()
        writer.close()


# ------------------------------------------------------------------------------------------------
# The command line's data-set makers (i2j dataset simulate | acquire).


def parse_size(text: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` (a data set's image size, px) → ``(width, height)``, or a DatasetError naming ``--size``."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise DatasetError(f"--size {text!r}: write it as WIDTHxHEIGHT, e.g. 480x330 or 1080x720") from None
    if w < 16 or h < 16 or w > 8192 or h > 8192:
        raise DatasetError(f"--size {text!r}: width and height must be between 16 and 8192 px")
    return w, h


def _check_resume(out: Path, want: Mapping) -> None:
    """Refuse to resume a data set made with other settings (it would mix two experiments)."""
    p = out / "meta.json"
    if not p.is_file():
        return
    try:
        stored = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return  # DatasetWriter names the problem
    for k, v in want.items():
        if k in stored and stored[k] != v:
            raise DatasetError(f"cannot resume {out}: it was made with {k} = {stored[k]!r}, this run has {v!r}; "
                               "use the same settings, or another --out folder")


def simulate_dataset(out: str | Path, n: int, *, seed: int = 0, randomize: bool = False, size: str = "480x330",
                     setpoints: bool = False, progress: bool = True) -> dict:
    """``i2j dataset simulate``: ``n`` samples of the simulated rig into ``out`` (created or resumed),
    frames ``size`` (``WxH``), domain-randomised with ``randomize``, joint a at the real photographs'
    set-points with ``setpoints``. Returns the acquisition summary."""
    from rig.assembly import open_rig
    from rig.sim.arm import A_SETPOINTS, ArmParams
    from rig.sim.default import default_rig

    w, h = parse_size(size or "480x330")
    cfg = default_rig()
    cfg.camera.width, cfg.camera.height = w, h
    setpoints = {"a": A_SETPOINTS} if setpoints else None
    out = Path(out)
    settings = {"seed": int(seed), "randomize": bool(randomize), "image_size": [w, h],
                "targets": "setpoints" if setpoints else "uniform"}
    _check_resume(out, settings)
    meta = {**settings, "rig": "sim", "camera": {"source": "sim", "width": w, "height": h, "fps": cfg.camera.fps},
            "arm": ArmParams().as_dict(), "servos": {j.name: dict(j.sim) for j in cfg.joints},
            "limits": {j.name: [j.min, j.max] for j in cfg.joints}, "units": "rad"}
    t0 = time.perf_counter()
    with open_rig(cfg, seed=seed, randomize=randomize) as rig:
        summary = acquire(rig, out, n, seed=seed, targets=random_targets(cfg, seed, setpoints),
                          meta=meta, progress=progress)
        summary["sim_time_s"] = rig.clock.now()
    summary.update({"image_size": [w, h], "seed": int(seed), "randomize": bool(randomize),
                    "wall_s": time.perf_counter() - t0})
    return summary


def acquire_dataset(rig: str, out: str | Path, n: int, *, seed: int = 0, progress: bool = True) -> dict:
    """``i2j dataset acquire``: the protocol on any rig (``rig``: a rig file or ``sim``), ``n``
    samples into ``out`` (created or resumed). Returns the acquisition summary."""
    from rig.assembly import open_rig
    from rig.load import load_rig

    cfg = load_rig(rig)
    out = Path(out)
    settings = {"seed": int(seed), "rig": cfg.path}
    _check_resume(out, settings)
    meta = {**settings, "camera": {"source": cfg.camera.source, "width": cfg.camera.width,
                                   "height": cfg.camera.height, "fps": cfg.camera.fps},
            "limits": {j.name: [j.min, j.max] for j in cfg.joints}, "units": "rad"}
    t0 = time.perf_counter()
    with open_rig(cfg, seed=seed) as opened:
        summary = acquire(opened, out, n, seed=seed, meta=meta, progress=progress)
    summary["wall_s"] = time.perf_counter() - t0
    return summary
