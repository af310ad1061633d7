"""``i2j bench sim``: frames per second of the simulated camera's renderer, on one CPU core.

Renders arms at random joint values (a uniform in its limits, b uniform in ±5.24 rad) after a
warm-up (which also draws the cached background), pinned to one core with OpenCV's own threads
off, and reports the median rate of several repetitions at 480×330 and 1080×720, with and
without domain randomisation.
"""

from __future__ import annotations

import os
import platform
import statistics
import time

import cv2
import numpy as np

from rig.sim.default import LIMITS
from rig.sim.render import N_VARIANTS, background, render


def _fps(width: int, height: int, frames: int, reps: int, randomize: bool, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    qs = [{"a": rng.uniform(*LIMITS["a"]), "b": rng.uniform(*LIMITS["b"])} for _ in range(frames)]
    for v in range(N_VARIANTS) if randomize else ():
        background(width, height, v)   # the cached backgrounds are drawn once per size, not per frame
    for q in qs[:20]:  # warm-up: caches, allocator, code paths
        render(q, width, height, randomize=randomize, rng=rng)
    rates = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for q in qs:
            render(q, width, height, randomize=randomize, rng=rng if randomize else None)
        rates.append(frames / (time.perf_counter() - t0))
    return float(statistics.median(rates))


def run(quick: bool = False) -> dict:
    """The benchmark; ``quick`` renders fewer frames (a smoke run, not a figure to report)."""
    threads = cv2.getNumThreads()
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    try:
        cv2.setNumThreads(1)
        if affinity:
            os.sched_setaffinity(0, {min(affinity)})
        n, reps = (60, 1) if quick else (600, 5)
        out = {
            "fps_480x330": _fps(480, 330, n, reps, False),
            "fps_1080x720": _fps(1080, 720, max(30, n // 3), reps, False),
            "fps_480x330_randomized": _fps(480, 330, max(30, n // 3), reps, True),
            "frames": n, "repetitions": reps, "quick": quick, "cores": 1,
            "machine": f"{platform.machine()} {platform.processor() or ''} ({os.cpu_count()} cores)".strip(),
        }
    finally:
        cv2.setNumThreads(threads)
        if affinity:
            os.sched_setaffinity(0, affinity)
    return out
