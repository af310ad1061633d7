"""A model's reading error over its joints' ranges, on pictures the simulated camera takes at known
true poses (``controller.reading_error.reading_error_map``): per joint, the share of the grid read
with |error| > 0.05 rad, how much of that the served 2σ covers, where the camera sees the joint and
in its blind zones; over the rig's whole limits and over the soak's targets (5 % margin).

    python scripts/sim_reading_error.py [--rig hil] [--model sim] [--step-a 0.1] [--step-b 0.02]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from controller.reading_error import reading_error_map
from controller.servo_loop import loop_threads
from i2j.sensor import JointSensor
from rig.assembly import open_rig
from rig.load import load_rig


def _grid(cfg, steps: dict, margin: float) -> dict:
    out = {}
    for j in cfg.joints:
        lo, hi = j.min + margin * (j.max - j.min), j.max - margin * (j.max - j.min)
        out[j.name] = np.linspace(lo, hi, int(round((hi - lo) / steps[j.name])) + 1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default="hil")
    ap.add_argument("--model", default="sim")
    ap.add_argument("--step-a", type=float, default=0.1)
    ap.add_argument("--step-b", type=float, default=0.02)
    args = ap.parse_args()
    sensor = JointSensor.load(args.model)
    loop_threads(1, sensor)
    cfg = load_rig(args.rig)
    steps = {"a": args.step_a, "b": args.step_b}
    t0 = time.perf_counter()
    out = {"rig": args.rig, "model": args.model, "engine": sensor.engine, "blind_zones": sensor.blind_zones,
           "load_average": os.getloadavg()[0]}
    with open_rig(cfg) as rig:
        for name, margin in (("limits", 0.0), ("soak_targets", 0.05)):
            m = reading_error_map(sensor, rig.camera, _grid(cfg, steps, margin))
            out[name] = {k: m[k] for k in ("points", "grid", "joints")}
    out["wall_s"] = time.perf_counter() - t0
    print(json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main()
