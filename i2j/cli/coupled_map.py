"""``i2j coupled-map``: correct a joint's reading by two joints' readings, fitted on held-out frames."""

from __future__ import annotations

import argparse

from i2j.cli.common import add_command


def register(sub) -> None:
    p = add_command(sub, "coupled-map", coupled_map,
                    "correct a joint's reading by two joints' readings, fitted on held-out labelled frames")
    p.add_argument("--model", required=True, help="checkpoint path or shipped name")
    p.add_argument("--data", required=True, help="data-set folder of labelled frames the model was not trained on")
    p.add_argument("--range", dest="map_range", help="samples to fit on, as START:STOP (default: all)")
    p.add_argument("--out", required=True, help="checkpoint to write (.pt)")
    p.add_argument("--joint", action="append", help="NAME[:OTHER]: correct NAME by OTHER's reading (repeatable; "
                   "default: each joint of a 2-joint model by the other)")
    p.add_argument("--truth", choices=["auto", "true", "label"], default="auto",
                   help="fit to the true values (simulation) or the labels (default: true where every frame has them)")
    a = p.add_argument_group("advanced")
    a.add_argument("--other-knots", type=int, help="knots across the other joint's readings (default 10)")
    a.add_argument("--spacing", type=float, help="knot spacing across the joint's own readings, rad (default 0.25)")
    a.add_argument("--smooth", type=float, help="neighbour-difference penalty (default 3)")
    a.add_argument("--max-error", type=float, help="leave out frames read worse than this, rad (default 0.3)")


def coupled_map(args: argparse.Namespace) -> dict:
    """``i2j coupled-map --model MODEL --data DIR --out MODEL.pt [--range START:STOP] [--joint NAME[:OTHER]]``."""
    from i2j.learn.coupled_map_fit import coupled_map_checkpoint
    from i2j.learn.data import parse_range
    from rig.dataset import Dataset

    ds = Dataset(args.data)
    idx = parse_range(getattr(args, "map_range", None), len(ds), "--range") or list(range(len(ds)))
    kw = {k: getattr(args, k) for k in ("other_knots", "spacing", "smooth", "max_error") if getattr(args, k, None) is not None}
    return coupled_map_checkpoint(args.model, ds, idx, args.out, pairs=getattr(args, "joint", None),
                                  truth=getattr(args, "truth", "auto") or "auto", progress=not getattr(args, "json", False), **kw)
