"""``i2j bench sensor``: one frame end to end (BGR array in, values and σ out), side by side.

The default (the shipped ``sim`` model: ``fast`` or an ensemble of ``fast`` members) and the paper's VGG-16 at 300×300 run in one process on the same
480×330 frames with ``torch.set_num_threads(2)`` (the budget of a 2-core machine). Latency does
not depend on the weights' values, so where the shipped model is absent an untrained model of
the same architecture and input size stands in (the summary says which was used).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from i2j.sensor.models import build_model, default_preprocess
from i2j.sensor import WEIGHTS_DIR, JointSensor


def _sensor(arch: str, shipped: str | None, family: tuple[str, ...] = ()) -> tuple[JointSensor, str]:
    """The shipped model ``shipped`` if it is of ``arch`` (or of ``family``), else an untrained ``arch``."""
    if shipped and (WEIGHTS_DIR / f"{shipped}.pt").is_file():
        s = JointSensor.load(shipped)
        if s.arch == arch or s.arch in family:
            return s, f"shipped {shipped}"
    pre = default_preprocess(arch)
    torch.manual_seed(0)
    m = build_model(arch, 2, pre)
    d = {"arch": arch, "preprocess": pre.to_dict(), "joints": ["a", "b"], "state_dict": m.state_dict()}
    return JointSensor(m, d), "untrained (same architecture and input size)"


def time_sensor(sensor: JointSensor, frames: list[np.ndarray], n: int, warmup: int) -> dict:
    for i in range(warmup):
        sensor.predict([frames[i % len(frames)]])
    ts = []
    for i in range(n):
        t0 = time.perf_counter()
        v, s = sensor.predict([frames[i % len(frames)]])
        ts.append(time.perf_counter() - t0)
        assert np.isfinite(v).all() and (s > 0).all()
    ms = np.array(ts) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "mean_ms": float(ms.mean()), "n": n}


def bench_sensor(quick: bool = False, threads: int = 2, model: str | None = None) -> dict:
    """``model``: a checkpoint path or shipped name to time as the default (None: shipped ``sim``)."""
    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (330, 480, 3), dtype=np.uint8) for _ in range(8)]
    if model:
        fast, fast_src = JointSensor.load(model), str(model)
    else:
        # the real-time default as shipped: the sim model (a fast model or an ensemble of them)
        fast, fast_src = _sensor("fast", "sim", family=("fast_ensemble",))
    vgg, vgg_src = _sensor("vgg16", None)
    r_fast = time_sensor(fast, frames, 40 if quick else 400, 5 if quick else 30)
    r_vgg = time_sensor(vgg, frames, 3 if quick else 20, 1 if quick else 3)
    r_fast.update(arch=fast.arch, weights=fast_src, input=[fast.preprocess.width, fast.preprocess.height],
                  engine=fast.engine)
    r_vgg.update(arch="vgg16", weights=vgg_src, input=[vgg.preprocess.width, vgg.preprocess.height], engine=vgg.engine)
    return {"models": {"fast": r_fast, "vgg16": r_vgg},
            "speedup_vs_vgg16": r_vgg["p50_ms"] / r_fast["p50_ms"],
            "frame": [480, 330], "threads": threads, "quick": quick,
            "targets": {"fast_p50_ms": 5.0, "fast_p99_ms": 10.0},
            "met": bool(r_fast["p50_ms"] <= 5.0 and r_fast["p99_ms"] <= 10.0)}
