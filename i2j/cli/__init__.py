"""The ``i2j`` command line: one layer over the four packages, one module per command group, each
handler beside its parser. Nothing imports it, and the library packages hold no argparse.

A handler imports the library only when its subcommand runs, so ``i2j --help`` and ``i2j dataset
info`` start fast and never load torch. A handler takes the parsed ``argparse.Namespace`` and
returns a summary dict (or None). The key ``"exit_code"`` of the summary, when present, is the
exit status (0 done, 1 failed); the rest is printed as one JSON object with ``--json``, or as
readable lines without it.

Commands that can move a servo (:data:`MOVING`) run under ``i2j.cli.signals.stop_on_signals``:
SIGTERM, SIGINT and SIGHUP end them as a normal close does (every servo torque-off, the recording
closed), exit 143 / 130 / 129. ``--inject`` (a hardware-in-the-loop rig only) makes its fault plan
active for the command (``rig.faults``).

Errors: any exception with an ``exit_code`` attribute (the project's user-facing errors) is one
line on stderr and that status; ``FileNotFoundError``/``PermissionError`` likewise with 2; a
usage error is argparse's message and 2. Anything else is a bug, and keeps its traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys

from i2j.cli import adapt, backtest, bench, calibrate, coupled_map, dataset, evaluate, replay, rig, servo, train
from i2j.cli.common import finite, print_text
from i2j.cli.signals import Stopped, stop_on_signals

#: the commands that can move a servo: they run under stop_on_signals (and every ``bench``)
MOVING = ("servo", "demo", "calibrate", "dataset acquire", "rig move")

#: the command groups, in the order ``i2j --help`` lists them
GROUPS = (servo.register_demo, dataset, train, evaluate, adapt, coupled_map, servo.register_servo, calibrate,
          replay, rig, backtest, bench)


def _version() -> str:
    from i2j import __version__

    return __version__


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="i2j",
        description="A fixed camera as a joint sensor for a tendon-driven continuum arm, and a servo loop closed on it.",
    )
    ap.add_argument("--version", action="version", version=f"i2j {_version()}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for group in GROUPS:
        (group if callable(group) else group.register)(sub)
    return ap


def _faults(args: argparse.Namespace):
    """The ``--inject`` plan made active for the command (``rig.faults``); refused (exit 2) unless
    the rig is a hardware-in-the-loop one."""
    texts = getattr(args, "inject", None)
    if not texts:
        return contextlib.nullcontext()
    from rig import load_rig
    from rig.faults import FaultPlan, active

    plan = FaultPlan.parse(texts)
    plan.check_rig(load_rig(getattr(args, "rig", None) or "sim"))  # open_rig's check, before anything runs
    return active(plan)


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not hasattr(args, "json"):
        args.json = False
    command = " ".join(x for x in (args.command, getattr(args, "dataset_command", None),
                                   getattr(args, "rig_command", None), getattr(args, "what", None)) if x)
    try:
        with contextlib.ExitStack() as stack:
            if command in MOVING or command.startswith("bench"):
                stack.enter_context(stop_on_signals())
            stack.enter_context(_faults(args))
            summary = args.handler(args)
    except Stopped as e:
        print(f"i2j {command}: {e}; every servo released as on a normal close", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"i2j {command}: interrupted", file=sys.stderr)
        return 130
    except (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError) as e:
        print(f"i2j {command}: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:
        code = getattr(e, "exit_code", None)
        if code is None:
            raise
        print(f"i2j {command}: error: {e}", file=sys.stderr)
        return int(code)
    code = 0
    if isinstance(summary, dict):
        summary = dict(summary)
        code = int(summary.pop("exit_code", 0))
        printed = summary.pop("_printed", False)  # the handler wrote its own readable output
        if args.json:
            print(json.dumps(finite(summary), indent=None, sort_keys=False))
        elif not printed:
            print_text(finite(summary))
    elif isinstance(summary, int):
        code = summary
    return code


def entry() -> None:  # console script
    """Run :func:`main` and exit with its status, promptly.

    Everything the command opened is closed by then (``finally``); the exit hooks (``atexit``) run
    and the output is flushed, but the interpreter's teardown of its modules is skipped: with torch
    and rerun loaded it took 1.2-2.5 s on the shared 2-core machine, and a command stopped by a
    signal or a lost adapter must be gone within 0.5 s."""
    import atexit
    import logging
    import os

    code = main()
    try:
        atexit._run_exitfuncs()
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)


if __name__ == "__main__":
    entry()
