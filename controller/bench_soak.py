"""``i2j bench soak --rig hil --minutes M``: the loop driven without pause for M minutes (a benchmark, not a test).

Random targets across the joint ranges (5 % margin), one after the other with no rest between,
through one loop on one open rig (a hardware-in-the-loop rig runs on the wall clock through the
real driver). A run the watchdog stops is followed by a fresh loop on the same rig, as an operator
would. Each target has the bench's time (``bench_loop.target_timeout``: three times the
speed-limited minimum duration of the move plus 2 s); one neither reached nor stopped is listed
under ``missed`` with its cause (:func:`miss_cause`):

- ``timed out``: not reached by the loop's own criterion in its time;
- ``off target: dead-reckoned in a blind zone``: the estimate converged, the truth is more than
  0.05 rad off, and the target lies in the sensor's blind zone of that joint (tendon slack: the
  loop places the joint there by dead reckoning from the zone's edge, docs/controller.md);
- ``off target: the sensor's reading error``: the estimate converged where the camera sees the
  joint, and the truth's error is within 0.05 rad plus the sensor's own reading error at the
  truth (``controller.reading_error``: the picture the simulated camera takes there);
- ``off target: the stack``: none of these (the loop's own failure).

Per minute: targets tried, reached (by the true joints within 0.05 rad where the rig knows
them), stopped safely, the process's resident memory (RSS, MB), the loop's event list (``events``:
the events in memory, capped by ``controller.event_log.EVENT_CAP``; ``events_logged``: every event
so far), compute p99 (ms), overruns and the longest overrun streak. The whole run: RSS growth from
the end of the first minute to the end, whether every target was reached or stopped safely, the
misses by cause, ``stack_failures`` (timed out or off target by the stack: the misses the sensor
does not explain) and the events counted by kind and level.
"""

from __future__ import annotations

import math
import time

import numpy as np

TOL = 0.05
TIMED_OUT, BLIND, SENSOR, STACK = ("timed out", "off target: dead-reckoned in a blind zone",
                                   "off target: the sensor's reading error", "off target: the stack")
CAUSES = (TIMED_OUT, BLIND, SENSOR, STACK)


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
        events = []                 # the event logs of those loops (their counts)
        t0 = opened.clock.now()
        while opened.clock.now() - t0 < 60.0 * minutes:
            m = {"minute": len(per_minute) + 1, "targets": 0, "reached": 0, "stopped": 0}
            n0, over0 = len(loop.timer.compute) + loop.timer.dropped, replaced["overruns"] + loop.faults()["overruns"]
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
                if not ok and not res.stopped:  # neither: say which target, and why it was missed
                    missed.append({"minute": m["minute"], "target": dict(res.targets), "truth": truth,
                                   "true_error": err, **miss_cause(sensor, opened.camera, res, truth)})
                streak = max(streak, loop.max_streak)
                if res.stopped:  # a fresh loop (filter, law) on the same rig, the same timer
                    m["stopped"] += 1
                    replaced["overruns"] += loop.faults()["overruns"]
                    events.append(loop.events)
                    timer = loop.timer
                    loop = build_loop(opened, sensor)
                    loop.timer = timer
            comp = np.asarray(loop.timer.compute[max(0, n0 - loop.timer.dropped):]) * 1e3  # this minute's frames
            m.update(rss_mb=rss_mb(), events=len(loop.events),
                     events_logged=sum(e.total for e in events + [loop.events]),
                     overruns=replaced["overruns"] + loop.faults()["overruns"] - over0,
                     longest_overrun_streak=streak,
                     compute_p99_ms=float(np.percentile(comp, 99)) if len(comp) else math.nan)
            per_minute.append(m)
    total = {k: sum(m[k] for m in per_minute) for k in ("targets", "reached", "stopped")}
    by_cause = {c: sum(x["ended"] == c for x in missed) for c in CAUSES}
    return {"rig": cfg.path, "minutes": minutes, **total,
            "rss_growth_mb": per_minute[-1]["rss_mb"] - per_minute[0]["rss_mb"] if per_minute else math.nan,
            "every_target_reached_or_stopped_safely": total["reached"] + total["stopped"] >= total["targets"],
            "missed_by_cause": by_cause, "stack_failures": by_cause[TIMED_OUT] + by_cause[STACK],
            "event_counts": event_counts(events + [loop.events]), "missed": missed, "per_minute": per_minute}


def event_counts(logs) -> dict:
    """The counts of several loops' ``controller.event_log.EventLog`` s, summed."""
    from controller.event_log import EVENT_CAP

    out = {"total": 0, "kept": 0, "dropped": 0, "cap": EVENT_CAP, "by_kind": {}, "by_level": {}}
    for log in logs:
        c = log.counts()
        for k in ("total", "kept", "dropped"):
            out[k] += c[k]
        for k in ("by_kind", "by_level"):
            for name, n in c[k].items():
                out[k][name] = out[k].get(name, 0) + n
    return out


def miss_cause(sensor, camera, res, truth: dict | None) -> dict:
    """Why a target the loop did not stop on was missed (see the module docstring): ``{"ended":
    one of CAUSES, "reading_error": {joint: {"error", "sigma", "within_2sigma"}} (rad; whether the
    served σ flagged the error) of the joints off target}``.
    ``sensor``: the ``JointSensor``; ``camera``: the rig's (a simulated one renders the truth)."""
    if not res.reached:
        return {"ended": TIMED_OUT}
    if not truth or not hasattr(camera, "image_at"):  # no truth to render: nothing explains the miss
        return {"ended": STACK}
    from controller.reading_error import in_blind_zone, reading_error

    off = [n for n in res.targets if abs(truth[n] - res.targets[n]) > TOL]
    seen = reading_error(sensor, camera, truth)
    out = {"reading_error": {n: {**seen[n], "within_2sigma": abs(seen[n]["error"]) <= 2.0 * seen[n]["sigma"]}
                             for n in off if n in seen}}
    causes = set()
    for n in off:
        if in_blind_zone(sensor, n, res.targets[n]):
            causes.add(BLIND)
        elif n in seen and abs(truth[n] - res.targets[n]) <= TOL + abs(seen[n]["error"]):
            causes.add(SENSOR)
        else:
            causes.add(STACK)
    out["ended"] = next(c for c in (STACK, BLIND, SENSOR) if c in causes)
    return out
