"""Sensorless calibration on the simulated rig: the camera and the trained sensor are the only
measurement of the joint; the servo's offset, gain, dead band, backlash, time constant and dead
time come out with their uncertainties, then the loop runs with and without the calibration.

    python examples/sensorless_calibration.py [--model sim] [--out calib.toml]

The same from the command line: ``i2j calibrate --rig RIG.toml --model sim --out calib.toml --report rep``.
"""

from __future__ import annotations

import argparse

from controller.calibrate import calibrate, loop_comparison, summary, write_report
from controller.calibration import save_calibration
from i2j.sensor import JointSensor
from rig.rigfile import parse_rig

# A simulated rig whose joint b hides clear imperfections (the rig file's keys; rad, s).
RIG = {
    "camera": {"source": "sim", "width": 480, "height": 330, "fps": 30},
    "joint": [
        {"name": "a", "servo": "sim", "min": 9.4, "max": 11.2},
        {"name": "b", "servo": "sim", "min": -5.24, "max": 5.24, "offset": 0.1, "gain": 1.05,
         "backlash": 0.15, "deadband": 0.05, "tau": 0.09, "dead_time": 0.03},
    ],
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="sim")
    ap.add_argument("--out", default="calib.toml")
    ap.add_argument("--report", default="calibration-report")
    args = ap.parse_args()

    cfg = parse_rig(RIG, "example-rig")
    sensor = JointSensor.load(args.model)
    result = calibrate(cfg, sensor, joints=["b"], progress=print)
    s = summary(result, cfg)
    write_report(result, args.report, s)
    b = s["joints"]["b"]
    if not s["trusted"]:
        print("not trusted:", *s["reasons"], sep="\n  ")
        return
    for k in ("offset", "gain", "backlash", "deadband", "tau", "dead_time"):
        print(f"{k:10s} {b[k]:8.4f} ± {b['sigma'][k]:.4f}   (injected {b['injected'][k]:g})")
    for w in s["warnings"]:  # a static map the cross-check refused: the loop learns it online
        print("warning:", w)
    save_calibration(result["calibration"], args.out)
    print(f"wrote {args.out}; plots in {args.report}/")

    side = loop_comparison(cfg, lambda rig: sensor, result["calibration"], targets=8)
    for label in ("nominal", "calibrated"):
        r = side[label]
        print(f"{label:10s} reached {r['reached']}/8, median settling {r['settle_s']:.2f} s, "
              f"steady-state error {r['steady_error']:.3f} rad")


if __name__ == "__main__":
    main()
