"""Figures of docs/calibration.md: recovery of injected servo parameters on the simulated rig over
several seeds, and the loop without and with the calibration.

    python scripts/calibration_figures.py --sensor mock --seeds 8            # truth + noise stand-in
    python scripts/calibration_figures.py --sensor sim --seeds 3 --loop 10   # the shipped sim model

``--sensor mock`` uses ``tests/test_calibrate.py``'s MockSensor (the simulator's truth plus white
noise, blind in the slack): it measures the identification, not the vision. ``--sensor NAME|PATH``
loads an ``i2j.JointSensor``. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_calibrate import INJECTED, MockSensor, injected_rig  # noqa: E402

from controller.calibrate import calibrate, loop_comparison, summary  # noqa: E402
from rig.assembly import open_rig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sensor", default="mock", help="mock, or a model name/path for i2j.JointSensor")
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--loop", type=int, default=0, help="targets of the loop comparison (0: none)")
    ap.add_argument("--size", default=None, help="image size WxH (default: 96x66 for mock, 480x330 otherwise)")
    args = ap.parse_args()
    mock = args.sensor == "mock"
    w, h = (int(x) for x in (args.size or ("96x66" if mock else "480x330")).split("x"))
    model = None
    if not mock:
        import torch

        from i2j.sensor import JointSensor

        torch.set_num_threads(2)
        model = JointSensor.load(args.sensor)
    make = (lambda rig, s=0: MockSensor(rig.truth, seed=s)) if mock else (lambda rig, s=0: model)
    rows, out = [], {"sensor": args.sensor, "injected": INJECTED, "image": [w, h], "runs": []}
    calib = None
    for seed in range(args.seeds):
        cfg = injected_rig(w, h)
        t0 = time.perf_counter()
        with open_rig(cfg, seed=seed) as rig:
            res = calibrate(cfg, make(rig, seed), joints=["b"], rig=rig, n_boot=20, seed=seed)
        s = summary(res, cfg)
        b = s["joints"]["b"]
        run = {"seed": seed, "trusted": s["trusted"], "reasons": s["reasons"], "wall_s": time.perf_counter() - t0,
               "frames": b.get("frames"), "span": b.get("span"), "residual_rms": b.get("residual_rms"),
               # False: the cross-check refused the offset and gain (the loop learns them online)
               "static_map_trusted": b.get("static_map_trusted"),
               "cross_check_rms": (b.get("cross_check") or {}).get("rms")}
        if s["trusted"]:
            calib = calib or res["calibration"]
            run["values"] = {k: b[k] for k in INJECTED}
            run["sigma"] = b["sigma"]
            rel = {k: (b[k] - INJECTED[k]) / INJECTED[k] for k in ("backlash", "deadband", "tau")}
            absd = {k: b[k] - INJECTED[k] for k in ("offset", "gain", "dead_time")}
            run["error"] = {**absd, **{k + "_rel": v for k, v in rel.items()}}
            rows.append([abs(absd["offset"]), abs(rel["backlash"]), abs(rel["deadband"]), abs(rel["tau"])])
        out["runs"].append(run)
    if rows:
        r = np.array(rows)
        out["max_abs"] = dict(zip(("offset_rad", "backlash_rel", "deadband_rel", "tau_rel"), r.max(0).tolist()))
        out["within_targets"] = int(np.sum((r[:, 0] < 0.02) & (r[:, 1] < 0.2) & (r[:, 2] < 0.2) & (r[:, 3] < 0.15)))
    out["trusted"] = sum(x["trusted"] for x in out["runs"])
    out["static_map_trusted"] = sum(bool(x["static_map_trusted"]) for x in out["runs"])
    if args.loop and calib is not None:
        c = loop_comparison(injected_rig(w, h), make, calib, targets=args.loop, seed=1)
        out["loop"] = {k: {x: c[k][x] for x in ("reached", "settle_s", "steady_error", "unsettled")}
                       for k in ("nominal", "calibrated")}
    print(json.dumps(out, default=lambda x: None if isinstance(x, float) and not math.isfinite(x) else float(x)))


if __name__ == "__main__":
    main()
