"""Record a short closed-loop run on the simulated rig, then replay it offline: the sensor re-run
on the recorded images, a fresh filter and the RTS smoother against the recorded truth, and the
same ServoLoop driven by the images with its servos replaced by recorders.

    python examples/replay_run.py [--model sim] [--out run.rrd]

The same from the command line: ``i2j servo --rig sim --model sim --target b=-1.5 --record run.rrd``,
then ``i2j replay run.rrd --model sim --report replay-report``.
"""

from __future__ import annotations

import argparse

from controller.replay import replay, write_report
from controller.servo_loop import build_loop
from i2j.sensor import JointSensor
from rig.assembly import open_rig
from rig.load import load_rig
from rig.telemetry import Recorder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="sim")
    ap.add_argument("--out", default="run.rrd")
    ap.add_argument("--report", default="replay-report")
    args = ap.parse_args()

    sensor = JointSensor.load(args.model)
    cfg = load_rig("sim")
    with open_rig(cfg) as rig, Recorder(args.out, joints=rig.joints) as rec:
        loop = build_loop(rig, sensor, recorder=rec)
        for b in (-1.0, -2.5, -0.8):
            r = loop.run({"a": 10.68, "b": b}, timeout=4.0)
            print(f"target b={b}: reached {r.reached} in {r.frames} frames")

    res = replay(args.out, model=args.model)
    write_report(res, args.report)
    s = res.summary()
    print(f"replayed {s['frames']} frames at {s['speedup']:.1f}x real time (truncated: {s['truncated']})")
    for n, j in s["joints"].items():
        print(f"  {n}: estimate RMSE recorded {j['rmse_old']:.4f}, replayed {j['rmse_new']:.4f}, "
              f"smoothed {j['rmse_smoothed']:.4f} rad")
    print(f"report in {args.report}/")


if __name__ == "__main__":
    main()
