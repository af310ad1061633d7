"""``i2j servo`` and ``i2j demo``: drive joints to targets using only the camera.

``i2j servo --rig sim|RIG.toml --model MODEL --target a=10.2,b=1.0 [--record RUN.rrd] [--calib CALIB.toml]
[--timeout S]``: one target; exit 0 when reached, 1 when not (or stopped by the watchdog), 2 for a
bad target (outside the limits, unknown joint) — refused before anything moves.

``i2j demo [--rig sim|hil|RIG.toml]``: the simulated rig (default), the shipped ``sim`` model, a
sequence of targets across the range, a Rerun recording; the summary names the recording and how
to open it. Simulated time on the simulated rig: the loop runs as fast as the computer allows, the
servos and the camera as they would at 30 Hz; on ``--rig hil`` (emulated servos behind the real
driver) everything runs on the wall clock.
"""

from __future__ import annotations

import math
import time

import numpy as np

from controller.limits import check_targets, limits_from_rig, parse_targets


def _open(rig_arg: str, seed: int = 0, **kw):
    from rig.assembly import open_rig
    from rig.load import load_rig

    cfg = load_rig(rig_arg)
    return cfg, (lambda: open_rig(cfg, realtime=False, seed=seed, **kw))


def _recorder(path: str | None, joints: list[str]):
    if not path:
        return None
    from rig.telemetry import Recorder

    return Recorder(path, joints=joints)


def run_servo(rig: str, model: str, target: str, record: str | None = None, calib: str | None = None,
              timeout: float = 10.0) -> dict:
    """``i2j servo`` as a function: drive the joints of ``rig`` (``sim`` | ``hil`` | a rig file) to
    ``target`` (``NAME=Q[,NAME=Q]``, rad) with ``model``; the summary, ``exit_code`` 1 when not reached."""
    cfg, opener = _open(rig)
    limits = limits_from_rig(cfg)
    targets = check_targets(parse_targets(target), limits)  # exit 2 before anything moves
    from controller.rig_sensor import check_sensor_joints
    from controller.servo_loop import build_loop, loop_threads
    from i2j.sensor import JointSensor

    sensor = JointSensor.load(model)
    loop_threads(1, sensor)
    check_sensor_joints(sensor, cfg.joint_names)  # exit 2 before anything moves
    t0 = time.perf_counter()
    with opener() as rig:
        rec = _recorder(record, rig.joints)
        try:
            loop = build_loop(rig, sensor, calib=calib, recorder=rec)
            result = loop.run(targets, timeout=float(timeout or 10.0))
        finally:
            if rec is not None:
                rec.close()
    out = result.summary()
    out.update({"record": record, "wall_s": time.perf_counter() - t0,
                "timing": loop.timing(), "design": loop.law.designs(),
                "events": [e["text"] for e in loop.events if e["level"] in ("warn", "error")],
                "event_counts": loop.events.counts(),
                "faults": loop.faults(), "exit_code": 0 if result.reached else 1})
    return out


def demo_targets(cfg, n: int = 6, seed: int = 0) -> list[dict[str, float]]:
    """``n`` targets spread over the limits (10 % margin), alternating sides so every move is long."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        t = {}
        for j in cfg.joints:
            lo, hi = j.min + 0.1 * (j.max - j.min), j.max - 0.1 * (j.max - j.min)
            mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
            side = 1.0 if k % 2 == 0 else -1.0
            t[j.name] = float(mid + side * half * rng.uniform(0.3, 1.0))
        out.append(t)
    return out


def run_demo(model: str = "sim", record: str | None = "demo.rrd", seed: int = 0, n_targets: int = 6,
             timeout: float = 6.0, sensor=None, rig: str = "sim") -> dict:
    """The demo as a function: returns the summary dict (printed by ``i2j demo``)."""
    from controller.rig_sensor import check_sensor_joints
    from controller.servo_loop import build_loop, loop_threads

    cfg, opener = _open(rig or "sim", seed=seed)
    if sensor is None:
        from i2j.sensor import JointSensor

        sensor = JointSensor.load(model)
    loop_threads(1, sensor)
    check_sensor_joints(sensor, cfg.joint_names)  # exit 2 before anything moves
    targets = demo_targets(cfg, n_targets, seed)
    t0 = time.perf_counter()
    runs = []
    with opener() as rig:
        rec = _recorder(record, rig.joints)
        try:
            loop = build_loop(rig, sensor, recorder=rec)
            for tg in targets:
                res = loop.run(tg, timeout=timeout)
                runs.append(res.summary())
                if res.stopped:
                    break
        finally:
            if rec is not None:
                rec.close()
    wall = time.perf_counter() - t0
    timing = loop.timing()
    return {"reached": all(r["reached"] for r in runs) and len(runs) == len(targets),
            "targets": len(targets), "reached_count": sum(r["reached"] for r in runs),
            "frames": loop.frames, "simulated_s": rig.clock.now(), "wall_s": wall, "rig": cfg.path,
            "realtime": bool(rig.clock.realtime),
            "recording": record, "open_with": f"rerun {record}" if record else None,
            "compute_p99_ms": timing.get("compute", {}).get("p99_ms", math.nan),
            "telemetry_share": timing.get("telemetry_share", math.nan),
            "faults": loop.faults(), "event_counts": loop.events.counts(), "runs": runs,
            "design": loop.law.designs()}
