"""``i2j bench sim | sensor | filter | loop | replay | soak | all``: the project's benchmarks (``all``: every one but the soak)."""

from __future__ import annotations

import argparse
from typing import Any

from i2j.cli.common import add_command, add_inject


def register(sub) -> None:
    p = add_command(sub, "bench", bench, "benchmarks: sim | sensor | filter | loop | replay | soak | all")
    p.add_argument("what", choices=["sim", "sensor", "filter", "loop", "replay", "soak", "all"])
    p.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run, not a figure to report)")
    p.add_argument("--model", help="model for sensor/loop/replay benches (default: the shipped sim model)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--minutes", type=float, default=10.0, help="soak: minutes to run (default 10)")
    a = p.add_argument_group("loop")
    a.add_argument("--calib", help="loop: also run with this CALIB.toml, side by side with the uncalibrated loop")
    a.add_argument("--calibrate", action="store_true", help="loop: first calibrate the simulated rig sensorlessly with the same model (i2j calibrate), then run with and without that calibration side by side")
    a.add_argument("--rig", help="loop/soak: 'sim' (default) or a rig file whose servos and camera are simulated (its joints' sim keys are the imperfections injected, e.g. examples/rigs/sim_injected.toml); 'hil' or emulated joints: the wall-clock bench through the real driver, side by side with the simulated-time bench on the same targets")
    add_inject(a)


def bench(args: argparse.Namespace) -> dict:
    if args.what == "all":
        out: dict[str, Any] = {}
        for name in ("sim", "sensor", "filter", "loop", "replay"):
            out[name] = BENCHES[name](argparse.Namespace(**{**vars(args), "what": name}))
        # the engine the sensor ran on (sensor and replay benches say it too, beside VGG-16's)
        out["engine"] = out["sensor"].get("engine")
        return out
    return BENCHES[args.what](args)


def bench_sim(args: argparse.Namespace) -> dict:
    from rig.sim.bench import run

    return run(quick=bool(getattr(args, "quick", False)))


def bench_sensor(args: argparse.Namespace) -> dict:
    from i2j.evaluate.bench import bench_sensor as run

    return run(quick=bool(getattr(args, "quick", False)), model=getattr(args, "model", None))


def bench_filter(args: argparse.Namespace) -> dict:
    from controller.bench_filter import run

    quick = bool(getattr(args, "quick", False))
    out = run(20.0 if quick else 300.0, int(getattr(args, "seed", 0) or 0))
    out["quick"] = quick
    if not quick and not all(out["targets"].values()):
        out["exit_code"] = 1
    return out


def bench_loop(args: argparse.Namespace) -> dict:
    from controller.bench_loop import bench as run

    return run(quick=bool(getattr(args, "quick", False)), model=getattr(args, "model", None) or "sim",
               seed=int(getattr(args, "seed", 0) or 0), rig=getattr(args, "rig", None) or "sim",
               calib=getattr(args, "calib", None), calibrate=bool(getattr(args, "calibrate", False)))


def bench_replay(args: argparse.Namespace) -> dict:
    from controller.bench_replay import run_bench

    quick = bool(getattr(args, "quick", False))
    out = run_bench(model=getattr(args, "model", None) or "sim", targets=3 if quick else 20,
                    repeats=1 if quick else 3, seed=int(getattr(args, "seed", 0) or 0))
    out["quick"] = quick
    if not quick and not out["meets_target"]:
        out["note"] = "below the target: see load_average (a shared machine) before reading it as the code's"
    return out


def bench_soak(args: argparse.Namespace) -> dict:
    from controller.bench_soak import soak

    return soak(rig=getattr(args, "rig", None) or "hil", minutes=float(getattr(args, "minutes", 10.0) or 10.0),
                model=getattr(args, "model", None) or "sim", seed=int(getattr(args, "seed", 0) or 0))


BENCHES = {"soak": bench_soak, "sim": bench_sim, "sensor": bench_sensor, "filter": bench_filter, "loop": bench_loop, "replay": bench_replay}
