"""``i2j bench replay``: how much faster than real time ``i2j replay`` runs (target: 10×).

Records a short run of the loop on the simulated rig — ``controller.servo_loop.build_loop`` with
the shipped model (or ``--model``), a Rerun recording with the camera's 480×330 JPEG images as
``i2j servo --record`` writes it; joint a held at 10.68 rad, ``targets`` random targets of joint b
in [-3.0, -0.4] rad, 3 s each at most — to a temporary ``.rrd``, then replays it in this process
(``controller.replay.replay``): with the recorded readings, and with the sensor re-run on the
images (``--model``) as ``i2j replay`` runs it (prefetch where a core is free), prefetched,
sequential (all three on one torch thread), and sequential on torch's own thread count (the path
before prefetch), side by side. One warm-up replay each (imports,
first-call costs), then ``repeats`` each, interleaved; the figures are the medians. ``speedup`` is
the recording's duration over the replay's work (a model's load is once per process and not
counted, as in ``i2j replay``). The load average is reported beside: the figures are only as
good as the cores were free.
"""

from __future__ import annotations

import os
import statistics
import tempfile
from pathlib import Path

import numpy as np

#: The speed-up ``i2j replay RUN.rrd --model MODEL`` should reach on a 2-core CPU.
TARGET = 10.0


def record_bench_run(path, model: str = "sim", targets: int = 20, seed: int = 0, sensor=None) -> dict:
    """Record the loop's run described in the module docstring to ``path``; ``{"frames", "targets"}``."""
    import torch

    from controller.servo_loop import build_loop, loop_threads
    from i2j.sensor import JointSensor
    from rig.assembly import open_rig
    from rig.load import load_rig
    from rig.telemetry import Recorder

    cfg = load_rig("sim")
    sensor = sensor or JointSensor.load(model)
    before = torch.get_num_threads()
    loop_threads(1)  # as the live loop runs
    try:
        with open_rig(cfg, seed=seed) as rig, Recorder(path, joints=[j.name for j in cfg.joints]) as rec:
            loop = build_loop(rig, sensor, recorder=rec)
            rng = np.random.default_rng(seed + 1)
            for _ in range(targets):
                loop.run({"a": 10.68, "b": float(rng.uniform(-3.0, -0.4))}, timeout=3.0)
            frames = loop.frames
    finally:
        torch.set_num_threads(before)
    return {"frames": int(frames), "targets": int(targets)}


def run_bench(model: str = "sim", targets: int = 20, repeats: int = 3, seed: int = 0) -> dict:
    from controller.replay import replay
    from i2j.sensor import JointSensor

    sensor = JointSensor.load(model)  # one object for every replay: a load picks traced or plain by timing
    with tempfile.TemporaryDirectory(prefix="i2j-bench-replay-") as tmp:
        path = Path(tmp) / "run.rrd"
        info = record_bench_run(path, model, targets, seed, sensor=sensor)
        cases = {"recorded_readings": dict(model=None),
                 "model": dict(model=sensor),  # as `i2j replay --model` runs: prefetch where a core is free
                 "model_prefetch": dict(model=sensor, prefetch=True),
                 "model_sequential": dict(model=sensor, prefetch=False),
                 # the path before prefetch: one batch after the other, the network on torch's own threads
                 "model_sequential_torch_threads": dict(model=sensor, prefetch=False, threads=None)}
        runs: dict[str, list[dict]] = {k: [] for k in cases}
        load = []
        for k, kw in cases.items():
            replay(path, **kw)  # warm-up
        for _ in range(max(1, repeats)):
            for k, kw in cases.items():
                load.append(os.getloadavg()[0])
                runs[k].append(replay(path, **kw).summary())
    out: dict = {"recording": {**info, "recording_s": runs["recorded_readings"][0]["recording_s"],
                               "images": "480x330 JPEG"},
                 "model_name": str(model), "engine": sensor.engine, "repeats": max(1, repeats),
                 "target_speedup": TARGET}
    for k, rs in runs.items():
        med = lambda key: statistics.median(r[key] for r in rs)  # noqa: E731
        out[k] = {"speedup": med("speedup"), "speedups": [round(r["speedup"], 2) for r in rs],
                  "work_s": statistics.median(r["wall_s"] - r["model_load_s"] for r in rs),
                  "sensor_s": med("sensor_s"), "loop_s": med("loop_s"), "filter_s": med("filter_s"),
                  "cpu_s": med("cpu_s")}
        if k != "recorded_readings":
            out[k].update(prefetch=[r["sensor_prefetch"] for r in rs], threads=rs[0]["sensor_threads"],
                          prepare_cpu_s=med("sensor_prepare_cpu_s"))
    out["meets_target"] = bool(out["model"]["speedup"] >= TARGET and out["recorded_readings"]["speedup"] >= TARGET)
    out["load_average"] = {"min": min(load), "max": max(load)}
    out["cpus"] = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return out
