"""``i2j rig check | move``: find every part of a rig, and move one joint open loop."""

from __future__ import annotations

import argparse

from i2j.cli.common import add_command, add_inject


def register(sub) -> None:
    r = sub.add_parser("rig", help="check and move a rig", description="check and move a rig")
    rsub = r.add_subparsers(dest="rig_command", metavar="ACTION")
    rsub.required = True
    p = add_command(rsub, "check", check, "find and report every part of a rig")
    p.add_argument("--rig", required=True, help="rig file (TOML), 'sim' or 'hil'")
    p = add_command(rsub, "move", move, "move one joint open loop, within its limits")
    p.add_argument("--rig", required=True, help="rig file (TOML), 'sim' or 'hil'")
    add_inject(p)
    p.add_argument("--joint", required=True)
    p.add_argument("--q", type=float, required=True, help="joint target, rad")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the joint to arrive (default 5)")
    p.add_argument("--hold", action="store_true", help="leave torque on at exit (default: torque off)")


def check(args: argparse.Namespace) -> dict:
    """``i2j rig check --rig RIG.toml [--json]``."""
    from rig import load_rig
    from rig.tools import check_rig

    cfg = load_rig(args.rig)
    r = check_rig(cfg)
    if not getattr(args, "json", False):
        _print_check(cfg, r)
        r["_printed"] = True
    r["exit_code"] = 1 if r["missing"] else 0
    return r


def _print_check(cfg, r: dict) -> None:
    print(f"rig {cfg.path}")
    for name, j in r["joints"].items():
        if j.get("servo") == "emulated":
            head = (f"  joint {name}: emulated {j['model']} (Protocol {j['protocol']}, {j['mode']}) id {j['id']} on "
                    f"{j['port']}, through the real driver")
            print(f"{head}: present (model number {j['model_number']}), q = {j['position']:+.4f} rad (tick {j['ticks']})"
                  if j["present"] else f"{head}: MISSING — {j.get('error', 'no answer')}")
            continue
        if j.get("servo") == "sim":
            pos = "" if j["position"] is None else f", q = {j['position']:+.4f} rad"
            print(f"  joint {name}: simulated{pos}")
            continue
        head = f"  joint {name}: {j['model']} id {j['id']} on {j['port']}"
        if j["present"]:
            print(f"{head}: present (model number {j['model_number']}), q = {j['position']:+.4f} rad "
                  f"(tick {j['ticks']}), torque {'on' if j.get('torque') else 'off'}")
        else:
            print(f"{head}: MISSING — {j.get('error', 'no answer')}")
    c = r["camera"]
    print(f"  camera {c['source']}: " + (f"ok, {c['width']}x{c['height']}" if c["ok"] else f"MISSING — {c.get('error')}"))
    if "gripper" in r:
        g = r["gripper"]
        print(f"  gripper {g['port']}: " + (f"ok, {'on' if g['on'] else 'off'}" if g["ok"] else f"MISSING — {g.get('error')}"))
    print("all parts found" if not r["missing"] else f"missing: {', '.join(r['missing'])}")


def move(args: argparse.Namespace) -> dict:
    """``i2j rig move --rig RIG.toml --joint NAME --q Q [--json]``."""
    from rig import load_rig
    from rig.errors import RigFileError
    from rig.tools import TargetError, move_joint

    cfg = load_rig(args.rig)
    try:
        cfg.joint(args.joint)
    except RigFileError as e:
        raise TargetError(str(e)) from None
    return move_joint(cfg, args.joint, float(args.q), timeout=getattr(args, "timeout", None),
                      hold=bool(getattr(args, "hold", False)))
