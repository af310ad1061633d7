"""``i2j adapt``: session adaptation of a model from a few labelled frames of today's rig."""

from __future__ import annotations

import argparse

from i2j.cli.common import add_command


def register(sub) -> None:
    p = add_command(sub, "adapt", adapt, "session adaptation from a few labelled frames")
    p.add_argument("--model", required=True, help="checkpoint path or shipped name")
    p.add_argument("--data", required=True, help="data-set folder of today's labelled frames")
    p.add_argument("--range", dest="adapt_range", help="samples to adapt on, as START:STOP")
    p.add_argument("--out", required=True, help="adapted checkpoint to write (.pt)")
    p.add_argument("--correction", choices=["sides", "line"],
                   help="per joint: an offset each side of a split (default: each tendon drifts on its own) "
                        "or one gain and offset ('line')")
    a = p.add_argument_group("advanced")
    a.add_argument("--head-steps", type=int, help="fine-tune steps of the head after the correction (default 0)")
    a.add_argument("--full-steps", type=int, help="fine-tune steps of every weight before the correction (default 0)")


def adapt(args: argparse.Namespace) -> dict:
    """``i2j adapt --model MODEL --data DIR --out MODEL.pt [--range START:STOP]``."""
    from i2j.learn.adapt import AdaptConfig, adapt_checkpoint
    from i2j.learn.data import parse_range
    from rig.dataset import Dataset

    ds = Dataset(args.data)
    idx = parse_range(getattr(args, "adapt_range", None), len(ds), "--range") or list(range(len(ds)))
    cfg = AdaptConfig()
    if getattr(args, "head_steps", None) is not None:
        cfg.head_steps = args.head_steps
    if getattr(args, "full_steps", None) is not None:
        cfg.full_steps = args.full_steps
    if getattr(args, "correction", None) is not None:
        cfg.correction = args.correction
    return adapt_checkpoint(args.model, ds, idx, args.out, cfg)
