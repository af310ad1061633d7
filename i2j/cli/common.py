"""What every command module of the command line shares: adding a subcommand with its handler
and ``--json``, and writing a summary as JSON or readable lines."""

from __future__ import annotations

import argparse
import math
from typing import Any, Callable


def add_command(sub, name: str, handler: Callable | None, help: str, json_flag: bool = True) -> argparse.ArgumentParser:
    """A subcommand ``name`` of ``sub`` whose parsed arguments go to ``handler(args) -> summary``."""
    p = sub.add_parser(name, help=help, description=help)
    p.set_defaults(handler=handler)
    if json_flag:
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout (figures in rad and s)")
    return p


def add_inject(p: argparse.ArgumentParser) -> None:
    """``--inject KIND@SECONDS[:ARGS]`` (repeatable; a hardware-in-the-loop rig only): see ``rig.faults``."""
    p.add_argument("--inject", action="append", metavar="KIND@SECONDS[:ARGS]",
                   help="inject a fault while the command runs (repeatable; --rig hil or emulated joints only): "
                        "silent@T:JOINT[,N], error_bits@T:JOINT[,BITS], checksum@T:JOINT[,N], unplug@T, stall@T:S, "
                        "frozen@T:S, slow@T:S[,D], nan@T[:D]; T s after the rig opens")


def finite(obj: Any) -> Any:
    """JSON has no NaN: write non-finite floats as null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {str(k): finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalars
        try:
            return finite(obj.item())
        except (TypeError, ValueError):
            pass
    return obj


def print_text(obj: Any, indent: int = 0) -> None:
    """A summary as readable lines (nested dicts indented)."""
    pad = "  " * indent
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, dict) or (isinstance(v, list) and v and isinstance(v[0], dict)):
                print(f"{pad}{k}:")
                print_text(v, indent + 1)
            else:
                print(f"{pad}{k}: {_fmt(v)}")
    elif isinstance(obj, list):
        for v in obj:
            print_text(v, indent)
            print(f"{pad}--")
    else:
        print(f"{pad}{_fmt(obj)}")


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)
