"""The ``i2j`` command line: one layer over the four packages, one module per command group, each
handler beside its parser. Nothing imports it, and the library packages hold no argparse.

A handler imports the library only when its subcommand runs, so ``i2j --help`` and ``i2j dataset
info`` start fast and never load torch. A handler takes the parsed ``argparse.Namespace`` and
returns a summary dict (or None). The key ``"exit_code"`` of the summary, when present, is the
exit status (0 done, 1 failed); the rest is printed as one JSON object with ``--json``, or as
readable lines without it.

Errors: any exception with an ``exit_code`` attribute (the project's user-facing errors) is one
line on stderr and that status; ``FileNotFoundError``/``PermissionError`` likewise with 2; a
usage error is argparse's message and 2. Anything else is a bug, and keeps its traceback.
"""

from __future__ import annotations

import argparse
import json
import sys

from i2j.cli import adapt, backtest, bench, calibrate, coupled_map, dataset, evaluate, replay, rig, servo, train
from i2j.cli.common import finite, print_text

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


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not hasattr(args, "json"):
        args.json = False
    command = " ".join(x for x in (args.command, getattr(args, "dataset_command", None),
                                   getattr(args, "rig_command", None), getattr(args, "what", None)) if x)
    try:
        summary = args.handler(args)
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
    sys.exit(main())


if __name__ == "__main__":
    entry()
