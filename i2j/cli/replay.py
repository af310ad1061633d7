"""``i2j replay``: replay a logged run offline (the recorded readings, or the sensor re-run)."""

from __future__ import annotations

import argparse

from i2j.cli.common import add_command


def register(sub) -> None:
    p = add_command(sub, "replay", replay, "replay a logged run offline")
    p.add_argument("recording", help="RUN.rrd")
    p.add_argument("--model", help="re-run the sensor with this model (default: the recorded readings)")
    p.add_argument("--report", help="folder for the report (plots, summary.json, README.md)")
    p.add_argument("--rig", default="sim", help="rig file (TOML) or 'sim' the run was made on (limits, plants)")
    p.add_argument("--calib", help="calibration file (CALIB.toml) for the replayed filter and loop")


def replay(args: argparse.Namespace) -> dict:
    """``i2j replay RUN.rrd [--model MODEL] [--rig RIG] [--calib CALIB.toml] [--report DIR] [--json]``."""
    from controller.replay import replay as run_replay, write_report

    res = run_replay(args.recording, model=getattr(args, "model", None), rig=getattr(args, "rig", None) or "sim",
                     calib=getattr(args, "calib", None), progress=None)
    summ = res.summary()
    if getattr(args, "report", None):
        write_report(res, args.report)
        summ["report"] = str(args.report)
    return summ
