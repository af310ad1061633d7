"""``i2j dataset simulate | acquire | import | info | show``: make, import and inspect data sets."""

from __future__ import annotations

import argparse

from i2j.cli.common import add_command, add_inject


def register(sub) -> None:
    d = sub.add_parser("dataset", help="make, import and inspect data sets", description="make, import and inspect data sets")
    dsub = d.add_subparsers(dest="dataset_command", metavar="ACTION")
    dsub.required = True
    p = add_command(dsub, "simulate", simulate, "acquire a data set on the simulated rig")
    p.add_argument("--out", required=True, help="data-set folder to create or resume")
    p.add_argument("--n", type=int, required=True, help="number of samples")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--randomize", action="store_true", help="domain randomisation (lighting, pose, background, noise)")
    p.add_argument("--size", default="480x330", help="image size WxH (default 480x330; the paper's camera: 1080x720)")
    p.add_argument("--setpoints", action="store_true",
                   help="hold joint a at the real photographs' five set-points (default: uniform in its limits)")
    p.add_argument("--look", default="default", choices=["default", "ccr"],
                   help="ccr: the photographs' framing, board and arm, slack drawn anew per --block, drawn at the "
                        "joints without servos (docs/sim.md; a new data set only); default: the simulated rig")
    p.add_argument("--block", type=int, default=100, help="with --look ccr: samples per draw of the slack zones")
    p = add_command(dsub, "acquire", acquire, "acquire a data set on a rig (the paper's protocol)")
    p.add_argument("--rig", required=True, help="rig file (TOML), 'sim' or 'hil'")
    add_inject(p)
    p.add_argument("--out", required=True, help="data-set folder to create or resume")
    p.add_argument("--n", type=int, required=True, help="number of samples")
    p.add_argument("--seed", type=int, default=0)
    p = add_command(dsub, "import", import_, "import the publisher's photographs into an i2j data set")
    p.add_argument("--format", default="ccr", help="source format: ccr (the publisher's, as in data/ccr-real)")
    p.add_argument("src", help="source folder")
    p.add_argument("--out", required=True, help="data-set folder to create or resume")
    p = add_command(dsub, "info", info, "count, joints, ranges and image size of a data set")
    p.add_argument("dir", help="data-set folder")
    p.add_argument("--check", action="store_true", help="decode every image too")
    p = add_command(dsub, "show", show, "draw a contact sheet of a data set's images with their labels")
    p.add_argument("dir", help="data-set folder")
    p.add_argument("--out", help="PNG to write (default: DIR/sheet.png)")
    p.add_argument("--n", type=int, default=24, help="images on the sheet (spread evenly)")
    p.add_argument("--cols", type=int, default=6)
    p.add_argument("--title")


def simulate(args: argparse.Namespace) -> dict:
    from rig.acquisition import parse_size, simulate_dataset
    from rig.sim.arm import A_SETPOINTS
    from rig.sim.look_dataset import simulate_look_dataset

    if getattr(args, "look", "default") != "default":
        return simulate_look_dataset(args.out, args.n, look=args.look, seed=args.seed, block=args.block,
                                     randomize=args.randomize, a_values=A_SETPOINTS if args.setpoints else None,
                                     size=parse_size(args.size))

    return simulate_dataset(args.out, args.n, seed=args.seed, randomize=args.randomize,
                            size=getattr(args, "size", "480x330"), setpoints=getattr(args, "setpoints", False),
                            progress=not getattr(args, "json", False))


def acquire(args: argparse.Namespace) -> dict:
    from rig.acquisition import acquire_dataset

    return acquire_dataset(args.rig, args.out, args.n, seed=args.seed, progress=not getattr(args, "json", False))


def import_(args: argparse.Namespace) -> dict:
    from rig.ccr import import_ccr
    from rig.dataset import Dataset
    from rig.errors import DatasetError

    if args.format != "ccr":
        raise DatasetError(f"--format {args.format!r} is not known; the one format is 'ccr' (the publisher's)")
    n = import_ccr(args.src, args.out, progress=not args.json)
    return Dataset(args.out, check_images=False).info() | {"imported": n}


def info(args: argparse.Namespace) -> dict:
    from rig.dataset import Dataset

    return Dataset(args.dir, check_images="decode" if args.check else True).info()


def show(args: argparse.Namespace) -> dict:
    from rig.contact_sheet import write_contact_sheet
    from rig.dataset import Dataset

    ds = Dataset(args.dir)
    out = args.out or str(ds.root / "sheet.png")
    write_contact_sheet(ds, out, n=args.n, cols=args.cols, title=args.title or str(ds.root))
    return {"sheet": out, "count": len(ds)}
