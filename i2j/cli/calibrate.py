"""``i2j calibrate``: sensorless servo calibration through the camera and a model."""

from __future__ import annotations

import argparse
import math
import time

from i2j.cli.common import add_command, add_inject


def register(sub) -> None:
    p = add_command(sub, "calibrate", calibrate, "sensorless servo calibration")
    p.add_argument("--rig", required=True, help="rig file (TOML), 'sim' or 'hil'")
    add_inject(p)
    p.add_argument("--model", required=True, help="checkpoint path or shipped name")
    p.add_argument("--out", required=True, help="CALIB.toml to write")
    p.add_argument("--report", help="folder for plots, the raw records and summary.json")
    p.add_argument("--joints", help="comma list of joints to calibrate (default: every joint the model measures)")
    p.add_argument("--span", help="command window to keep the excitation in, as LO:HI (rad; write --span=-1.2:-0.9 for a negative LO)")
    a = p.add_argument_group("advanced")
    a.add_argument("--sigma-max", type=float, default=0.15, help="frames with a larger sensor σ are left out (rad)")
    a.add_argument("--n-boot", type=int, default=30, help="bootstrap refits for the uncertainties (default 30)")
    a.add_argument("--seed", type=int, default=0)


def _span(text: str | None) -> tuple[float, float] | None:
    from controller.calibration import CalibrationError

    if not text:
        return None
    try:
        lo, hi = (float(x) for x in str(text).split(":"))
    except ValueError:
        raise CalibrationError(f"--span {text!r}: write the command window as LO:HI in rad "
                               "(--span=-1.2:-0.9 for a negative LO)") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise CalibrationError(f"--span {text!r}: LO and HI must be finite with LO < HI (rad)")
    return lo, hi


def calibrate(args: argparse.Namespace) -> dict:
    """``i2j calibrate --rig sim|RIG.toml --model MODEL --out CALIB.toml [--report DIR] [--json]``."""
    from controller.calibrate import ExcitationPlan, calibrate as run_calibration, summary, write_report
    from controller.calibration import save_calibration
    from i2j.sensor import JointSensor
    from rig import load_rig

    cfg = load_rig(args.rig)
    sensor = JointSensor.load(args.model)
    if not hasattr(sensor, "name"):
        try:
            sensor.name = str(args.model)
        except AttributeError:
            pass
    plan = ExcitationPlan(seed=int(getattr(args, "seed", 0) or 0))
    span = _span(getattr(args, "span", None))
    joints = [j.strip() for j in args.joints.split(",")] if getattr(args, "joints", None) else None
    quiet = getattr(args, "json", False)
    t0 = time.perf_counter()
    res = run_calibration(cfg, sensor, joints=joints, plan=plan, span=span, seed=plan.seed,
                          sigma_max=float(getattr(args, "sigma_max", 0.15) or 0.15),
                          n_boot=int(getattr(args, "n_boot", 30) or 30),
                          progress=None if quiet else (lambda s: print(s, flush=True)))
    summ = summary(res, cfg)
    summ["wall_s"] = time.perf_counter() - t0
    if getattr(args, "report", None):
        write_report(res, args.report, summ)
        summ["report"] = str(args.report)
    # the file holds every joint's verdict; it is written when at least one joint is trusted
    if res["calibration"] is not None:
        save_calibration(res["calibration"], args.out)
    summ["calibration"] = str(args.out) if res["calibration"] is not None else None
    summ["exit_code"] = 0 if res["trusted"] else 1  # 0: every joint asked is trusted
    return summ
