"""``i2j demo`` and ``i2j servo``: drive joints to targets using only the camera."""

from __future__ import annotations

import argparse
import math

from i2j.cli.common import add_command, add_inject


def register_demo(sub) -> None:
    p = add_command(sub, "demo", demo, "end-to-end on the simulated rig with the shipped default model")
    p.add_argument("--rig", default="sim", help="'sim' (default, simulated time), 'hil' (emulated servos behind the "
                   "real driver, wall clock) or a rig file")
    add_inject(p)
    p.add_argument("--model", default="sim", help="model path or shipped name (default: sim)")
    p.add_argument("--record", default="demo.rrd", help="Rerun recording to write (default: demo.rrd)")
    p.add_argument("--seed", type=int, default=0)


def register_servo(sub) -> None:
    p = add_command(sub, "servo", servo, "drive joints to a target using only the camera")
    p.add_argument("--rig", required=True, help="rig file (TOML), 'sim' or 'hil'")
    add_inject(p)
    p.add_argument("--model", required=True, help="checkpoint path or shipped name")
    p.add_argument("--target", required=True, help="NAME=Q[,NAME=Q] in rad")
    p.add_argument("--record", help="Rerun recording to write (.rrd)")
    p.add_argument("--calib", help="calibration file (CALIB.toml) to load")
    p.add_argument("--timeout", type=float, default=10.0, help="give up after this many seconds (default 10)")


def servo(args: argparse.Namespace) -> dict:
    from controller.demo import run_servo

    return run_servo(args.rig, args.model, args.target, record=getattr(args, "record", None),
                     calib=getattr(args, "calib", None), timeout=float(getattr(args, "timeout", 10.0) or 10.0))


def demo(args: argparse.Namespace) -> dict:
    from controller.demo import run_demo

    out = run_demo(model=getattr(args, "model", "sim") or "sim", record=getattr(args, "record", "demo.rrd"),
                   seed=int(getattr(args, "seed", 0) or 0), rig=getattr(args, "rig", "sim") or "sim")
    out["exit_code"] = 0 if out["reached"] else 1
    if not getattr(args, "json", False):
        _print_demo(out, getattr(args, "model", "sim"))
        out["_printed"] = True
    return out


def _print_demo(out: dict, model: str) -> None:
    clock = "wall clock" if out.get("realtime") else f"{out['simulated_s']:.1f} s simulated"
    print(f"i2j demo: rig {out.get('rig', 'sim')}, model {model!r}, {out['targets']} targets, "
          f"{out['frames']} frames ({clock}, {out['wall_s']:.1f} s wall)")
    for k, r in enumerate(out["runs"]):
        figs = ", ".join(f"{n} {j['start']:+.2f}→{j['target']:+.2f} rad: final {j['final']:+.3f}, "
                         + (f"settled {j['settle_s']:.2f} s" if math.isfinite(j["settle_s"]) else "not within ±0.05")
                         + f", overshoot {j['overshoot']:.3f}" for n, j in r["joints"].items())
        print(f"  target {k + 1}: {'reached' if r['reached'] else 'NOT reached'} in {r['frames']} frames — {figs}"
              + (f" [stopped: {r.get('stop_reason')}]" if r.get("stopped") else ""))
    print(f"  loop compute p99 {out['compute_p99_ms']:.1f} ms (telemetry {100 * out['telemetry_share']:.0f} %)")
    if out["recording"]:
        print(f"recording: {out['recording']} — open it with: {out['open_with']}")
