"""``i2j bench sensor``: one frame end to end (BGR array in, values and σ out), side by side.

The default (the shipped ``sim`` model: ``fast`` or an ensemble of ``fast`` members), loaded as
``JointSensor.load`` loads it (its engine: ONNX Runtime where installed, else torch; 1 intra-op
thread on ONNX Runtime, the live loop's setting), and the paper's VGG-16 at 300×300 run in one
process on the same 480×330 frames, in interleaved rounds so that a change of load on a shared
machine falls on both. VGG-16 runs on the default's engine and on torch, on ``threads`` threads
(the budget of a 2-core machine); the default is timed on ``threads`` threads too. Latency does
not depend on the weights' values, so VGG-16 (and the default, where the shipped model is absent)
is an untrained model of the same architecture and input size (the summary says which was used).
The load average before and after is reported: the figures are only as good as the cores were free.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from i2j.sensor import WEIGHTS_DIR, JointSensor
from i2j.sensor.engine import usable_cores

#: the issue's targets for the default, one frame end to end: p50, p99 (ms), speed-up over VGG-16
TARGETS = {"p50_ms": 2.5, "p99_ms": 5.0, "speedup_vs_vgg16": 80.0}


def untrained_sensor(arch: str, tmp: Path, engine: str, threads: int) -> JointSensor:
    """An untrained ``arch`` at its default input size, saved to ``tmp`` and loaded on ``engine``."""
    import torch

    from i2j.sensor.checkpoint import save_checkpoint
    from i2j.sensor.models import build_model, default_preprocess

    pre = default_preprocess(arch)
    torch.manual_seed(0)
    m = build_model(arch, 2, pre)
    p = save_checkpoint(tmp / f"{arch}.pt", {"arch": arch, "preprocess": pre.to_dict(), "joints": ["a", "b"],
                                              "state_dict": m.state_dict()})
    return JointSensor.load(p, engine=engine, threads=threads)


def _default(model: str | None, tmp: Path) -> tuple[JointSensor, str]:
    if model:
        return JointSensor.load(model), str(model)
    if (WEIGHTS_DIR / "sim.pt").is_file():
        s = JointSensor.load("sim")
        if s.arch in ("fast", "fast_ensemble"):
            return s, "shipped sim"
    return untrained_sensor("fast", tmp, "auto", 1), "untrained (same architecture and input size)"


def time_sensor(sensor: JointSensor, frames: list[np.ndarray], n: int, warmup: int) -> list[tuple[float, float]]:
    """``n`` single-frame ``predict`` calls after ``warmup``: each one's (wall s, this thread's CPU s)."""
    for i in range(warmup):
        sensor.predict([frames[i % len(frames)]])
    ts = []
    for i in range(n):
        t0, c0 = time.perf_counter(), time.thread_time()
        v, s = sensor.predict([frames[i % len(frames)]])
        ts.append((time.perf_counter() - t0, time.thread_time() - c0))
        assert np.isfinite(v).all() and (s > 0).all()
    return ts


def _figures(sensor: JointSensor, ts: list[tuple[float, float]], src: str) -> dict:
    ms, cpu = np.array([t[0] for t in ts]) * 1e3, np.array([t[1] for t in ts]) * 1e3
    # the calling thread's CPU time: on one network thread (and 1-thread ONNX Runtime does all its
    # work in the caller), what a frame costs a free core; wall time is what the loop waits
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "cpu_p50_ms": float(np.percentile(cpu, 50)), "cpu_p99_ms": float(np.percentile(cpu, 99)),
            "mean_ms": float(ms.mean()), "n": len(ts), "arch": sensor.arch, "weights": src,
            "input": [sensor.preprocess.width, sensor.preprocess.height], "engine": sensor.engine,
            "threads": sensor.threads}


def bench_sensor(quick: bool = False, threads: int = 2, model: str | None = None) -> dict:
    """``model``: a checkpoint path or shipped name to time as the default (None: shipped ``sim``).

    ``models``: ``fast`` (the default as loaded: 1 thread), ``fast_threads`` (on ``threads``),
    ``vgg16`` (the default's engine, on ``threads``), ``vgg16_torch``; ``speedup_vs_vgg16`` is
    VGG-16's p50 on the default's engine over the default's as loaded (1 thread: VGG-16 is given
    the cores, the default one); ``same_threads`` is the default and VGG-16 both on ``threads``
    threads: their p50 ratio and whether the default meets the targets there."""
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (330, 480, 3), dtype=np.uint8) for _ in range(8)]
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="i2j-bench-sensor-") as tmp:
        fast, src = _default(model, Path(tmp))
        fast_t = JointSensor.load(fast.path, engine="auto", threads=threads)  # the default on `threads` threads
        # VGG-16 on the default's engine (a nearest-neighbour default has none: the auto engine)
        vgg = untrained_sensor("vgg16", Path(tmp), fast.engine if fast.engine != "numpy" else "auto", threads)
        vgg_torch = vgg if vgg.engine == "torch" else JointSensor.load(vgg.path, engine="torch", threads=threads)
        cases = {"fast": fast, "fast_threads": fast_t, "vgg16": vgg, "vgg16_torch": vgg_torch}
        n = {"fast": 40 if quick else 400, "fast_threads": 20 if quick else 200, "vgg16": 3 if quick else 16,
             "vgg16_torch": 2 if quick else 16}
        rounds = 1 if quick else 4
        ts: dict[str, list[tuple[float, float]]] = {k: [] for k in cases}
        for r in range(rounds):
            for k, s in cases.items():
                if s.engine == "torch":  # torch has one setting for the process: each case sets its own
                    s.set_threads(1 if k == "fast" else threads)
                ts[k] += time_sensor(s, frames, n[k] // rounds, (10 if k.startswith("fast") else 1) if r == 0 else 2)
    out = {k: _figures(s, ts[k], src if k.startswith("fast") else "untrained (same architecture and input size)")
           for k, s in cases.items()}
    speed = out["vgg16"]["p50_ms"] / out["fast"]["p50_ms"]
    same = out["vgg16"]["p50_ms"] / out["fast_threads"]["p50_ms"]
    return {"engine": fast.engine, "models": out, "speedup_vs_vgg16": speed,
            "same_threads": {"threads": threads, "speedup_vs_vgg16": same,
                             "met": bool(out["fast_threads"]["p50_ms"] <= TARGETS["p50_ms"]
                                         and out["fast_threads"]["p99_ms"] <= TARGETS["p99_ms"]
                                         and same >= TARGETS["speedup_vs_vgg16"])},
            "speedup_vs_vgg16_torch": out["vgg16_torch"]["p50_ms"] / out["fast"]["p50_ms"],
            "frame": [480, 330], "threads": threads, "quick": quick, "targets": TARGETS,
            "met": bool(out["fast"]["p50_ms"] <= TARGETS["p50_ms"] and out["fast"]["p99_ms"] <= TARGETS["p99_ms"]
                        and speed >= TARGETS["speedup_vs_vgg16"]),
            "load_average": {"before": load0, "after": os.getloadavg()[0]},
            "cpus": usable_cores()}
