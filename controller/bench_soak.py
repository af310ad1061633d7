"""``i2j bench soak --rig hil --minutes M``: the loop driven without pause for M minutes (a benchmark, not a test).

Random targets across the joint ranges (5 % margin), one after the other with no rest between,
through one loop on one open rig (a hardware-in-the-loop rig runs on the wall clock through the
real driver). A run the watchdog stops is followed by a fresh loop on the same rig, as an operator
would. Each target has the bench's time (``bench_loop.target_timeout``: three times the
speed-limited minimum duration of the move plus 2 s); one neither reached nor stopped is listed
under ``missed`` with how it ended (timed out, or reached by the estimate but off by the truth).
Per minute: targets tried, reached (by the true joints within 0.05 rad where the rig knows
them), stopped safely, the process's resident memory (RSS, MB), the loop's event list, compute
p99 (ms), overruns and the longest overrun streak. The whole run: RSS growth from the end of the
first minute to the end, and whether every target was reached or stopped safely.
"""

from __future__ import annotations

import math
import time

import numpy as np

TOL = 0.05


def rss_mb() -> float:
    """This process's resident memory, MB (Linux ``/proc``; NaN elsewhere)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def soak(rig: str = "hil", minutes: float = 10.0, model: str = "sim", seed: int = 0) -> dict:
    """The soak (see the module docstring); figures in rad, s, ms, MB."""
    from controller.bench_loop import bench_rig, random_targets, target_timeout
    from controller.servo_loop import build_loop, loop_threads
    from i2j.sensor import JointSensor
    from rig.assembly import open_rig

    sensor = JointSensor.load(model)
    loop_threads(1, sensor)
    cfg = bench_rig(rig)
    targets = iter(random_targets(cfg, 1_000_000, seed + 1))
    per_minute: list[dict] = []
    missed: list[dict] = []
    with open_rig(cfg, seed=seed) as opened:
        loop = build_loop(opened, sensor)
        replaced = {"overruns": 0}  # counted by loops the watchdog stopped and a fresh one replaced
        t0 = opened.clock.now()
        while opened.clock.now() - t0 < 60.0 * minutes:
            m = {"minute": len(per_minute) + 1, "targets": 0, "reached": 0, "stopped": 0}
            n0, over0 = len(loop.timer.compute), replaced["overruns"] + loop.faults()["overruns"]
            loop.max_streak = 0
            streak = 0
            while opened.clock.now() - t0 < 60.0 * min(m["minute"], minutes):
                tg = next(targets)
                plants = {n: law.plant for n, law in loop.law.joints.items()}
                res = loop.run(tg, timeout=target_timeout(tg, opened.truth() or tg, plants))
                m["targets"] += 1
                truth = opened.truth()
                err = max(abs(truth[n] - res.targets[n]) for n in res.targets) if truth else math.nan
                ok = bool(res.reached and (not truth or err <= TOL))
                m["reached"] += ok
                if not ok and not res.stopped:  # neither: say which target, and how it ended
                    missed.append({"minute": m["minute"], "target": dict(tg), "true_error": err,
                                   "ended": "off target" if res.reached else "timed out"})
                streak = max(streak, loop.max_streak)
                if res.stopped:  # a fresh loop (filter, law) on the same rig, the same timer
                    m["stopped"] += 1
                    replaced["overruns"] += loop.faults()["overruns"]
                    timer = loop.timer
                    loop = build_loop(opened, sensor)
                    loop.timer = timer
            comp = np.asarray(loop.timer.compute[n0:]) * 1e3
            m.update(rss_mb=rss_mb(), events=len(loop.events),
                     overruns=replaced["overruns"] + loop.faults()["overruns"] - over0,
                     longest_overrun_streak=streak,
                     compute_p99_ms=float(np.percentile(comp, 99)) if len(comp) else math.nan)
            per_minute.append(m)
    total = {k: sum(m[k] for m in per_minute) for k in ("targets", "reached", "stopped")}
    return {"rig": cfg.path, "minutes": minutes, **total,
            "rss_growth_mb": per_minute[-1]["rss_mb"] - per_minute[0]["rss_mb"] if per_minute else math.nan,
            "every_target_reached_or_stopped_safely": total["reached"] + total["stopped"] >= total["targets"],
            "missed": missed, "per_minute": per_minute}
