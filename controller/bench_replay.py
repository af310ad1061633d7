"""``i2j bench replay``: how much faster than real time ``i2j replay`` runs, and its start-up.

Three figures, the load average beside each (they are only as good as the cores were free):

- **Marginal speed and start-up, whole processes** (the issue's measure): ``i2j replay RUN.rrd
  --model MODEL --json`` as a user runs it, a fresh process each time, on the demo's recording
  (``i2j demo``: 6 targets, about 224 frames) and on a short one (one target of the run below);
  the marginal speed is the extra recording time over the extra wall time (the demo's against the
  short one), the start-up is the short one's wall time less its recording time at that speed
  (imports, the model's load, the loop's design: what every replay pays once). Targets: ≥ 20×
  and ≤ 2 s.
- **In-process speed-up** (``speedup`` of the summary: recording time over the replay's work,
  the model's load not counted), on a recording of the loop on the simulated rig —
  ``controller.servo_loop.build_loop`` with the model, 480×330 JPEG images as ``i2j servo
  --record`` writes them; joint a held at 10.68 rad, ``targets`` random targets of joint b in
  [-3.0, -0.4] rad, 3 s each at most — with the recorded readings and with the sensor re-run.
- **The paper's VGG-16** (300×300, untrained: latency does not depend on the weights' values),
  re-run in-process on the short recording, on the model's engine: the same in-process speed-up.

One warm-up each, then ``repeats``, interleaved; the figures are the medians.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from i2j.sensor.engine import usable_cores

#: what ``i2j replay RUN.rrd --model MODEL`` should reach on a 2-core CPU: marginal speed (× real
#: time) and start-up (s)
TARGET = 20.0
TARGET_STARTUP_S = 2.0
ROOT = Path(__file__).resolve().parents[1]


def record_bench_run(path, model: str = "sim", targets: int = 20, seed: int = 0, sensor=None) -> dict:
    """Record the loop's run described in the module docstring to ``path``; ``{"frames", "targets"}``."""
    from controller.servo_loop import build_loop, loop_threads
    from i2j.sensor import JointSensor
    from rig.assembly import open_rig
    from rig.load import load_rig
    from rig.telemetry import Recorder

    cfg = load_rig("sim")
    sensor = sensor or JointSensor.load(model)
    before = sensor.threads
    loop_threads(1, sensor)  # as the live loop runs
    try:
        with open_rig(cfg, seed=seed) as rig, Recorder(path, joints=[j.name for j in cfg.joints]) as rec:
            loop = build_loop(rig, sensor, recorder=rec)
            rng = np.random.default_rng(seed + 1)
            for _ in range(targets):
                loop.run({"a": 10.68, "b": float(rng.uniform(-3.0, -0.4))}, timeout=3.0)
            frames = loop.frames
    finally:
        sensor.set_threads(before)
    return {"frames": int(frames), "targets": int(targets)}


def replay_process(path, model: str) -> float:
    """Wall seconds of ``i2j replay PATH --model MODEL --json`` as a fresh process."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "i2j", "replay", str(path), "--model", str(model), "--json"],
                       capture_output=True, text=True, env=env, timeout=600)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"i2j replay {path} failed ({r.returncode}): {r.stderr.strip()[-500:]}")
    return wall


def _recording_s(path) -> tuple[int, float]:
    from rig.telemetry import IMAGE_PATH, read_recording

    t = np.asarray(read_recording(path)[IMAGE_PATH].times, float)
    return len(t), float(t[-1] - t[0])


def marginal(short, long, model: str, repeats: int) -> dict:
    """The marginal speed and the start-up of whole ``i2j replay`` processes (module docstring)."""
    (n_s, d_s), (n_l, d_l) = _recording_s(short), _recording_s(long)
    replay_process(short, model)  # warm-up: the OS's file cache
    walls: dict[str, list[float]] = {"short": [], "long": []}
    load = []
    for _ in range(max(1, repeats)):
        for k, p in (("short", short), ("long", long)):
            load.append(os.getloadavg()[0])
            walls[k].append(replay_process(p, model))
    w_s, w_l = statistics.median(walls["short"]), statistics.median(walls["long"])
    speed = (d_l - d_s) / (w_l - w_s) if w_l > w_s else float("inf")
    return {"speedup": speed, "startup_s": w_s - d_s / speed, "short": {"frames": n_s, "recording_s": d_s,
            "wall_s": walls["short"]}, "long": {"frames": n_l, "recording_s": d_l, "wall_s": walls["long"]},
            "load_average": {"min": min(load), "max": max(load)}}


def _in_process(path, sensor, repeats: int, cases: dict) -> dict:
    """Replays of ``path`` in this process: per case its median speed-up and timings."""
    from controller.replay import replay

    runs: dict[str, list[dict]] = {k: [] for k in cases}
    load = []
    for k, kw in cases.items():
        replay(path, **kw)  # warm-up
    for _ in range(max(1, repeats)):
        for k, kw in cases.items():
            load.append(os.getloadavg()[0])
            runs[k].append(replay(path, **kw).summary())
    out: dict = {}
    for k, rs in runs.items():
        med = lambda key: statistics.median(r[key] for r in rs)  # noqa: E731
        out[k] = {"speedup": med("speedup"), "speedups": [round(r["speedup"], 2) for r in rs],
                  "work_s": statistics.median(r["wall_s"] - r["model_load_s"] for r in rs),
                  "sensor_s": med("sensor_s"), "loop_s": med("loop_s"), "filter_s": med("filter_s"),
                  "cpu_s": med("cpu_s"), "recording_s": rs[0]["recording_s"], "frames": rs[0]["frames"]}
        if kw.get("model") is not None:
            out[k].update(prefetch=[r["sensor_prefetch"] for r in rs], workers=[r["sensor_workers"] for r in rs],
                          threads=rs[0]["sensor_threads"],
                          engine=kw["model"].engine)
    out["load_average"] = {"min": min(load), "max": max(load)}
    return out


def run_bench(model: str = "sim", targets: int = 20, repeats: int = 3, seed: int = 0) -> dict:
    from controller.demo import run_demo
    from i2j.evaluate.bench import untrained_sensor
    from i2j.sensor import JointSensor

    sensor = JointSensor.load(model)  # one object for every in-process replay
    with tempfile.TemporaryDirectory(prefix="i2j-bench-replay-") as tmp:
        tmp = Path(tmp)
        info = record_bench_run(tmp / "run.rrd", model, targets, seed, sensor=sensor)
        record_bench_run(tmp / "short.rrd", model, 1, seed, sensor=sensor)
        run_demo(model=model, record=str(tmp / "demo.rrd"), seed=seed, sensor=sensor)
        whole = marginal(tmp / "short.rrd", tmp / "demo.rrd", str(model), repeats)
        inproc = _in_process(tmp / "run.rrd", sensor, repeats, {"recorded_readings": dict(model=None),
                                                                 "model": dict(model=sensor)})
        vgg = untrained_sensor("vgg16", tmp, sensor.engine, 1)
        inproc_vgg = _in_process(tmp / "short.rrd", vgg, 1, {"model": dict(model=vgg)})
    out: dict = {"engine": sensor.engine, "model_name": str(model), "repeats": max(1, repeats),
                 "recording": {**info, "recording_s": inproc["recorded_readings"]["recording_s"],
                               "images": "480x330 JPEG"},
                 "marginal": whole, "recorded_readings": inproc["recorded_readings"], "model": inproc["model"],
                 "vgg16": {**inproc_vgg["model"], "recording": "short", "load_average": inproc_vgg["load_average"]},
                 "load_average": inproc["load_average"],
                 "targets": {"marginal_speedup": TARGET, "startup_s": TARGET_STARTUP_S}}
    out["speedup_vs_vgg16"] = out["model"]["speedup"] / out["vgg16"]["speedup"]
    out["meets_target"] = bool(whole["speedup"] >= TARGET and whole["startup_s"] <= TARGET_STARTUP_S)
    out["cpus"] = usable_cores()
    return out
