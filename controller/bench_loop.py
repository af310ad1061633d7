"""``i2j bench loop``: the closed loop on the simulated rig at 30 Hz with the shipped model in it.

Phase 1 — positioning: ``targets`` random targets across the joint ranges (5 % margin), one after
the other, each run until the loop's convergence criterion (estimate within 0.05 rad for
``hold_frames`` frames). Per target: the speed-limited minimum duration of the move
``max_j |Δq_j| / v_j`` (v = the servo's speed limit, 6.2 rad/s for the AX-12A), the settling time
(the last entry of the *true* joints into ±0.05 rad, all joints), their ratio, the overshoot (the
largest true excursion past the target in the direction of motion) and the final true error.
Loop compute (sensor + filter + control + telemetry, a Rerun recording written as in ``i2j
servo --record``) p50/p99 per frame, with telemetry's share.

Phase 2 — hostile camera: ``perturbed`` runs, each with one of the paper's perturbations on every
frame plus random bursts of occlusion (``controller.perturbed_camera``). A run *converges* (reached
and truly within 0.05 rad), *stops safely* (the watchdog held the servos), or times out. Every
command is checked against the limits and the true joints against the limits (+ the tolerance
band, the servo's own overrun at a limit): ``limit_violations`` must be 0.

The calibration hook: ``run_bench(calib=CALIB.toml)`` runs the same targets (same seeds) through
the calibrated loop; :func:`compare` runs both side by side.
Hardware in the loop (``--rig hil`` or emulated joints): phase 1 only, on the wall clock, through
the real driver and SDK (20 targets; ``--quick``: 4), side by side with the simulated-time bench on
the same targets and the same hidden imperfections (:func:`bench_hil`). Its figures add the loop's
missed frame deadlines (frame indices skipped), compute overruns (compute > the frame period) and
the machine's load average, which a wall-clock figure depends on.
"""

from __future__ import annotations

import math
import os
import tempfile
import time

import numpy as np

from controller.limits import limits_from_rig

TOL = 0.05


def target_timeout(target: dict[str, float], start: dict[str, float], plants: dict) -> float:
    """The time a bench gives one target, s: three times the speed-limited minimum duration of the
    move from ``start`` (rad) plus 2 s, at least 3 s."""
    t_min = max(abs(target[n] - start[n]) / plants[n].max_speed for n in target)
    return max(3.0, 3.0 * t_min + 2.0)


def random_targets(cfg, n: int, seed: int, margin: float = 0.05) -> list[dict[str, float]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        out.append({j.name: float(rng.uniform(j.min + margin * (j.max - j.min), j.max - margin * (j.max - j.min)))
                    for j in cfg.joints})
    return out


def _figures(summary: dict, plants: dict) -> dict:
    js = summary["joints"]
    t_min = max(abs(j["target"] - j["start"]) / plants[n].max_speed for n, j in js.items())
    settle = max((j["settle_s"] for j in js.values()), default=math.nan)
    if any(not math.isfinite(j["settle_s"]) for j in js.values()):
        settle = math.nan
    held = all(abs(j["error"]) <= TOL for j in js.values())
    settle_est = max((j["settle_s_estimate"] for j in js.values()), default=math.nan)
    if any(not math.isfinite(j["settle_s_estimate"]) for j in js.values()):
        settle_est = math.nan
    return {"reached": bool(summary["reached"] and held and math.isfinite(settle)),
            "loop_reached": bool(summary["reached"]), "frames": summary["frames"],
            "min_time_s": t_min, "settle_s": settle,
            "settle_ratio": settle / t_min if t_min > 0 and math.isfinite(settle) else math.nan,
            "settle_s_estimate": settle_est,
            "settle_ratio_estimate": settle_est / t_min if t_min > 0 and math.isfinite(settle_est) else math.nan,
            "overshoot": max(j["overshoot"] for j in js.values()),
            "error": max(abs(j["error"]) for j in js.values()),
            "stopped": summary.get("stopped"),
            "joints": {n: {k: j[k] for k in ("start", "target", "final", "error", "settle_s", "overshoot")}
                       for n, j in js.items()}}


class _LimitWatch:
    """Checks every command and every true joint value of a loop against the limits."""

    def __init__(self, loop, limits) -> None:
        self.loop, self.limits = loop, limits
        self.violations: list[str] = []
        self.max_excess = 0.0
        inner = loop._send

        def send(cmd, now):
            for n, u in cmd.items():
                lim = limits[n]
                if not lim.lo - 1e-9 <= u <= lim.hi + 1e-9:
                    self.violations.append(f"command {n}={u:.4f} outside [{lim.lo}, {lim.hi}] at t={now:.3f}")
            inner(cmd, now)
            tr = loop.truth() if loop.truth is not None else None
            for n, q in (tr or {}).items():
                lim = limits[n]
                ex = max(lim.lo - q, q - lim.hi, 0.0)
                self.max_excess = max(self.max_excess, ex)
                if ex > TOL:
                    self.violations.append(f"joint {n} truly at {q:.4f}, past [{lim.lo}, {lim.hi}] at t={now:.3f}")

        loop._send = send


def run_bench(model: str = "sim", targets: int = 50, perturbed: int = 12, seed: int = 0, calib=None,
              record: str | None = None, sensor=None, hold_frames: int = 10, threads: int = 1,
              rig: str = "sim", rig_cfg=None) -> dict:
    """Both phases (see the module docstring); returns the figures (rad, s, ms). ``threads``:
    the network's intra-op threads (``servo_loop.loop_threads``). ``rig``: ``"sim"`` or a rig file
    whose servos and camera are all simulated (:func:`simulated_rig`)."""
    from controller.rig_sensor import check_sensor_joints
    from controller.servo_loop import loop_threads

    if sensor is None:
        from i2j.sensor import JointSensor

        sensor = JointSensor.load(model)
    loop_threads(threads, sensor)
    cfg = rig_cfg if rig_cfg is not None else bench_rig(rig)
    if cfg.is_hil:
        perturbed = 0  # the hostile-camera phase is a simulated-time bench
    check_sensor_joints(sensor, cfg.joint_names)  # exit 2 before anything moves
    tmp = None
    if record is None:
        tmp = tempfile.TemporaryDirectory(prefix="i2j-bench-loop-")
        record = os.path.join(tmp.name, "bench.rrd")
    t_wall = time.perf_counter()
    pos = _positioning(cfg, sensor, calib, record, targets, seed, hold_frames)
    hostile, violations = _hostile_camera(cfg, sensor, calib, perturbed, seed, hold_frames)
    if tmp is not None:
        tmp.cleanup()
        record = None
    out = _bench_figures(pos, hostile, pos["violations"] + violations, calib is not None, threads)
    out.update(clock="wall" if cfg.is_hil else "simulated", rig=cfg.path, faults=pos["faults"],
               missed_frames=pos["faults"]["missed_frames"], overruns=pos["faults"]["overruns"],
               load_average=list(os.getloadavg()))
    out.update(per_target=pos["per_target"], wall_s=time.perf_counter() - t_wall,
               criteria={"tolerance_rad": TOL, "settle_ratio_max": 1.5, "overshoot_max": 0.1, "p99_ms_max": 15.0})
    if record:
        out["recording"] = record
    out["pass"] = bool(out["reached"] == out["targets"] and out["median_settle_ratio"] <= 1.5
                       and out["max_overshoot"] <= 0.1 and out["p99_ms"] <= 15.0 and out["limit_violations"] == 0
                       and out["perturbed"]["timed_out"] == 0)
    return out


def _positioning(cfg, sensor, calib, record: str, targets: int, seed: int, hold_frames: int) -> dict:
    """Phase 1: ``targets`` random targets one after the other on one simulated rig, recorded to
    ``record`` → per-target figures, frames, the loop timer's summary (ms), limit violations."""
    from controller.servo_loop import build_loop
    from rig.assembly import open_rig
    from rig.telemetry import Recorder

    per_target: list[dict] = []
    with open_rig(cfg, seed=seed) as rig, Recorder(record, joints=rig.joints) as rec:
        loop = build_loop(rig, sensor, calib=calib, recorder=rec, hold_frames=hold_frames)
        plants = {n: law.plant for n, law in loop.law.joints.items()}
        limits = limits_from_rig(cfg)
        watches = [_LimitWatch(loop, limits)]
        loops = [loop]
        timer = loop.timer
        for tg in random_targets(cfg, targets, seed + 1):
            res = loop.run(tg, timeout=target_timeout(tg, rig.truth() or tg, plants))
            per_target.append(_figures(res.summary(), plants))
            if res.stopped:  # a fresh loop (fresh filter and law) on the same rig, as an operator would
                loop = build_loop(rig, sensor, calib=calib, recorder=rec, hold_frames=hold_frames)
                loop.timer = timer
                watches.append(_LimitWatch(loop, limits))
                loops.append(loop)
        faults = {k: sum(lp.faults()[k] for lp in loops) for k in loops[0].faults()}
        return {"per_target": per_target, "frames": rec.frames, "timing": timer.summary(), "faults": faults,
                "violations": [v for w in watches for v in w.violations],
                "max_excess": max(w.max_excess for w in watches)}


def _hostile_camera(cfg, sensor, calib, perturbed: int, seed: int, hold_frames: int) -> tuple[list[dict], list[str]]:
    """Phase 2: ``perturbed`` runs, each on a fresh rig with one perturbation and occlusion bursts
    on every frame → (one outcome per run, the limit violations)."""
    from controller.perturbed_camera import PerturbedCamera
    from controller.servo_loop import build_loop
    from i2j.perturb import PERTURBATIONS
    from rig.assembly import open_rig

    hostile: list[dict] = []
    violations: list[str] = []
    for k in range(perturbed):
        name = PERTURBATIONS[k % len(PERTURBATIONS)]
        with open_rig(cfg, seed=seed + 100 + k) as rig:
            cam = PerturbedCamera(rig.camera, name, seed=seed + k)
            loop = build_loop(rig, sensor, calib=calib, camera=cam, hold_frames=hold_frames)
            watch = _LimitWatch(loop, limits_from_rig(cfg))
            tg = random_targets(cfg, 1, seed + 200 + k)[0]
            res = loop.run(tg, timeout=8.0)
            f = _figures(res.summary(), {n: law.plant for n, law in loop.law.joints.items()})
            # converged: the loop's own criterion held (the estimate within 0.05 rad for
            # hold_frames); within_tol: the truth too. stopped: the watchdog held the servos.
            outcome = "converged" if f["loop_reached"] else ("stopped" if res.stopped else "timeout")
            hostile.append({"perturbation": name, "outcome": outcome, "within_tol": f["reached"], "stopped": res.stopped,
                            "error": f["error"], "frames": f["frames"], "occluded_frames": cam.stats["occluded"],
                            "limit_violations": len(watch.violations), "max_excess_rad": watch.max_excess,
                            "rejected": loop.filter.stats.get("rejected", 0)})
            violations += watch.violations
    return hostile, violations


def _bench_figures(pos: dict, hostile: list[dict], violations: list[str], calibrated: bool, threads: int) -> dict:
    """The summary figures (rad, ms) of phase 1 (``pos``: :func:`_positioning`) and phase 2
    (``hostile``), with all the limit ``violations`` of both."""
    per_target, timing = pos["per_target"], pos["timing"]
    ratios = np.array([p["settle_ratio"] for p in per_target], float)
    ratios_est = np.array([p["settle_ratio_estimate"] for p in per_target], float)
    comp = timing.get("compute", {})
    return {
        "targets": len(per_target), "reached": sum(p["reached"] for p in per_target),
        "median_settle_ratio": float(np.nanmedian(ratios)) if np.isfinite(ratios).any() else math.nan,
        "max_settle_ratio": float(np.nanmax(ratios)) if np.isfinite(ratios).any() else math.nan,
        "settle_ratio_over": "targets whose true joints ended within the tolerance",
        "reached_by_estimate": sum(p["loop_reached"] for p in per_target),
        "median_settle_ratio_estimate": float(np.nanmedian(ratios_est)) if np.isfinite(ratios_est).any() else math.nan,
        "median_final_error": float(np.median([p["error"] for p in per_target])) if per_target else math.nan,
        "max_overshoot": max((p["overshoot"] for p in per_target), default=math.nan),
        "max_error": max((p["error"] for p in per_target), default=math.nan),
        "p99_ms": comp.get("p99_ms", math.nan), "p50_ms": comp.get("p50_ms", math.nan),
        "telemetry_share": timing.get("telemetry_share", math.nan),
        "p99_ms_without_telemetry": timing.get("compute_without_telemetry", {}).get("p99_ms", math.nan),
        "sections_ms": {k: v for k, v in timing.items() if isinstance(v, dict)}, "frames": pos["frames"],
        "calibrated": calibrated, "torch_threads": threads, "cpu_count": os.cpu_count(),
        "perturbed": {"runs": len(hostile), "converged": sum(h["outcome"] == "converged" for h in hostile),
                      "stopped_safely": sum(h["outcome"] == "stopped" for h in hostile),
                      "within_tol": sum(h["within_tol"] for h in hostile),
                      "timed_out": sum(h["outcome"] == "timeout" for h in hostile), "per_run": hostile},
        "limit_violations": len(violations), "violations": violations[:10], "max_excess_rad": pos["max_excess"],
    }


def compare(calib, **kw) -> dict:
    """The same bench without and with a calibration, side by side: ``{"nominal": …, "calibrated": …}``."""
    return {"nominal": run_bench(calib=None, **kw), "calibrated": run_bench(calib=calib, **kw)}


def simulated_rig(rig: str = "sim"):
    """The rig file ``rig`` (or the built-in ``"sim"``) for a bench: every servo ``"sim"`` and the
    camera ``"sim"`` — a bench drives its targets as fast as it can and reads the simulator's truth;
    on hardware use ``i2j servo``. A simulated joint's own keys in the rig file (offset, gain,
    backlash, … of ``rig.rigfile.SIM_KEYS``) are the imperfections injected."""
    from rig.errors import RigFileError
    from rig.load import load_rig

    cfg = load_rig(rig)
    real = [j.name for j in cfg.joints if j.servo != "sim"] + (["camera"] if cfg.camera.source != "sim" else [])
    if real:
        raise RigFileError(f"bench loop runs on a simulated rig; {cfg.path} has real parts ({', '.join(real)}): "
                           "set servo = \"sim\" and camera source = \"sim\" to bench it, or use 'i2j servo' on hardware")
    return cfg


def bench_rig(rig: str = "sim"):
    """The bench's rig: a hardware-in-the-loop one (emulated joints, ``hil``) as it is, else
    :func:`simulated_rig`."""
    from rig.load import load_rig

    cfg = load_rig(rig)
    return cfg if cfg.is_hil and cfg.camera.source == "sim" else simulated_rig(rig)


def as_simulated(cfg):
    """The rig ``cfg`` with every emulated joint simulated (same hidden imperfections, same limits)."""
    import dataclasses

    return dataclasses.replace(cfg, joints=[dataclasses.replace(j, servo="sim") if j.servo == "emulated" else j
                                            for j in cfg.joints], path=f"{cfg.path} (simulated time)")


def bench_hil(rig: str = "hil", targets: int = 20, **kw) -> dict:
    """The wall-clock bench through the real driver on ``rig``, and the simulated-time bench on the
    same targets, joints and imperfections: ``{..wall-clock figures.., "simulated_time": {...}}``."""
    cfg = bench_rig(rig)
    out = run_bench(targets=targets, perturbed=0, rig=rig, **kw)
    sim = run_bench(targets=targets, perturbed=0, rig_cfg=as_simulated(cfg), **kw)
    keys = ("targets", "reached", "median_settle_ratio", "median_final_error", "max_overshoot", "max_error", "p99_ms",
            "p50_ms", "missed_frames", "overruns", "wall_s", "clock")
    out["simulated_time"] = {k: sim[k] for k in keys}
    def targets_of(r):
        return [{n: j["target"] for n, j in p["joints"].items()} for p in r["per_target"]]

    out["same_targets"] = targets_of(out) == targets_of(sim)
    return out


def sensorless_calibration(out: str, model: str = "sim", seed: int = 0, sensor=None,
                           rig: str = "sim") -> tuple[str | None, dict]:
    """``i2j calibrate`` on the bench's simulated rig with the bench's model, the camera as the only
    measurement, written to ``out`` when trusted: ``(out or None when refused, its summary)``. The
    summary carries the fitted values, their σ, the injected (hidden) values and the errors (rad, s)."""
    from controller.calibrate import calibrate, summary
    from controller.calibration import save_calibration

    if sensor is None:
        from i2j.sensor import JointSensor

        sensor = JointSensor.load(model)
    cfg = simulated_rig(rig)
    t0 = time.perf_counter()
    res = calibrate(cfg, sensor, seed=seed)
    summ = summary(res, cfg)
    summ["wall_s"] = time.perf_counter() - t0
    if not res["trusted"]:
        return None, summ
    save_calibration(res["calibration"], out)
    return out, summ


def bench(quick: bool = False, model: str = "sim", seed: int = 0, rig: str = "sim", calib=None,
          calibrate: bool = False) -> dict:
    """``i2j bench loop`` as a function: the bench (``quick``: fewer targets), with ``calib`` (or,
    with ``calibrate``, a sensorless calibration made first) side by side with the uncalibrated loop."""
    from rig.load import load_rig

    if rig and load_rig(rig).is_hil:
        out = bench_hil(rig, targets=4 if quick else 20, model=model or "sim", seed=int(seed or 0), calib=calib)
        out["quick"] = quick
        return out
    kw = dict(model=model or "sim", targets=8 if quick else 50, perturbed=3 if quick else 12,
              seed=int(seed or 0), rig=rig or "sim")
    cal_summary = None
    with tempfile.TemporaryDirectory(prefix="i2j-bench-calib-") as tmp:
        if calibrate and not calib:
            # The product's flow: calibrate the servos through the camera and the same model,
            # then servo with that calibration (the file lives for the bench; its figures are in
            # the summary); a refused calibration leaves the bench uncalibrated.
            calib, cal_summary = sensorless_calibration(os.path.join(tmp, "CALIB.toml"), kw["model"], seed=kw["seed"],
                                                        rig=kw["rig"])
        out = _bench_side_by_side(calib, kw) if calib else run_bench(calib=None, **kw)
    if cal_summary is not None:
        out["sensorless_calibration"] = cal_summary
    out["quick"] = quick
    return out


def _bench_side_by_side(calib, kw: dict) -> dict:
    """The bench with ``calib`` and without, on the same targets and seeds: the calibrated figures
    on top, the uncalibrated ones under ``without_calibration``."""
    both = compare(calib, **kw)
    out = both["calibrated"]
    keys = ("targets", "reached", "median_settle_ratio", "median_final_error", "max_overshoot", "max_error", "p99_ms")
    out["without_calibration"] = {k: both["nominal"][k] for k in keys}
    return out
