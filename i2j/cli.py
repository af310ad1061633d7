"""The ``i2j`` command line: a thin face over the four packages. Nothing imports it.

Each subcommand names its handler as ``"module:function"``; the module is imported only when that
subcommand runs, so ``i2j --help`` and ``i2j dataset info`` start fast and never load torch.
A handler takes the parsed ``argparse.Namespace`` and returns a summary dict (or None). The key
``"exit_code"`` of the summary, when present, is the exit status (0 done, 1 failed); the rest is
printed as one JSON object with ``--json``, or as readable lines without it.

Errors: any exception with an ``exit_code`` attribute (the project's user-facing errors) is one
line on stderr and that status; ``FileNotFoundError``/``PermissionError`` likewise with 2; a
usage error is argparse's message and 2. Anything else is a bug, and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
from typing import Any, Callable

NOT_BUILT = "not built yet"


def _version() -> str:
    from i2j import __version__

    return __version__


# --------------------------------------------------------------------------------------------
# Handlers that are thin enough to live here (data-set chores; no torch).


def _dataset_import(args: argparse.Namespace) -> dict:
    from rig.ccr import import_ccr
    from rig.dataset import Dataset
    from rig.errors import DatasetError

    if args.format != "ccr":
        raise DatasetError(f"--format {args.format!r} is not known; the one format is 'ccr' (the publisher's)")
    n = import_ccr(args.src, args.out, progress=not args.json)
    return Dataset(args.out, check_images=False).info() | {"imported": n}


def _dataset_info(args: argparse.Namespace) -> dict:
    from rig.dataset import Dataset

    return Dataset(args.dir, check_images="decode" if args.check else True).info()


def _dataset_show(args: argparse.Namespace) -> dict:
    from rig.contact_sheet import write_contact_sheet
    from rig.dataset import Dataset

    ds = Dataset(args.dir)
    out = args.out or str(ds.root / "sheet.png")
    write_contact_sheet(ds, out, n=args.n, cols=args.cols, title=args.title or str(ds.root))
    return {"sheet": out, "count": len(ds)}


def _bench_all(args: argparse.Namespace) -> dict:
    out: dict[str, Any] = {}
    for name in ("sim", "sensor", "filter", "loop", "replay"):
        sub = argparse.Namespace(**{**vars(args), "what": name})
        try:
            out[name] = _call(BENCH[name], sub)
        except _NotBuilt as e:
            out[name] = {"error": str(e)}
    return out


BENCH = {
    "sim": "rig.sim.bench:cli",
    "sensor": "i2j.bench:cli",
    "filter": "controller.bench_filter:cli",
    "loop": "controller.bench_loop:cli",
    "replay": "controller.bench_replay:cli",
}


# --------------------------------------------------------------------------------------------
# The parser.


def _common(p: argparse.ArgumentParser, json_flag: bool = True) -> None:
    if json_flag:
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout (figures in rad and s)")


def _add(sub, name: str, handler: str | Callable, help: str, json_flag: bool = True) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=help, description=help)
    p.set_defaults(handler=handler)
    _common(p, json_flag)
    return p


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="i2j",
        description="A fixed camera as a joint sensor for a tendon-driven continuum arm, and a servo loop closed on it.",
    )
    ap.add_argument("--version", action="version", version=f"i2j {_version()}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = _add(sub, "demo", "controller.demo:cli_demo", "end-to-end on the simulated rig with the shipped default model")
    p.add_argument("--model", default="sim", help="model path or shipped name (default: sim)")
    p.add_argument("--record", default="demo.rrd", help="Rerun recording to write (default: demo.rrd)")
    p.add_argument("--seed", type=int, default=0)

    # dataset ...
    d = sub.add_parser("dataset", help="make, import and inspect data sets", description="make, import and inspect data sets")
    dsub = d.add_subparsers(dest="dataset_command", metavar="ACTION")
    dsub.required = True
    p = _add(dsub, "simulate", "rig.acquisition:cli_simulate", "acquire a data set on the simulated rig")
    p.add_argument("--out", required=True, help="data-set folder to create or resume")
    p.add_argument("--n", type=int, required=True, help="number of samples")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--randomize", action="store_true", help="domain randomisation (lighting, pose, background, noise)")
    p.add_argument("--size", default="480x330", help="image size WxH (default 480x330; the paper's camera: 1080x720)")
    p.add_argument("--setpoints", action="store_true",
                   help="hold joint a at the real photographs' five set-points (default: uniform in its limits)")
    p = _add(dsub, "acquire", "rig.acquisition:cli_acquire", "acquire a data set on a rig (the paper's protocol)")
    p.add_argument("--rig", required=True, help="rig file (TOML) or 'sim'")
    p.add_argument("--out", required=True, help="data-set folder to create or resume")
    p.add_argument("--n", type=int, required=True, help="number of samples")
    p.add_argument("--seed", type=int, default=0)
    p = _add(dsub, "import", _dataset_import, "import the publisher's photographs into an i2j data set")
    p.add_argument("--format", default="ccr", help="source format: ccr (the publisher's, as in data/ccr-real)")
    p.add_argument("src", help="source folder")
    p.add_argument("--out", required=True, help="data-set folder to create or resume")
    p = _add(dsub, "info", _dataset_info, "count, joints, ranges and image size of a data set")
    p.add_argument("dir", help="data-set folder")
    p.add_argument("--check", action="store_true", help="decode every image too")
    p = _add(dsub, "show", _dataset_show, "draw a contact sheet of a data set's images with their labels")
    p.add_argument("dir", help="data-set folder")
    p.add_argument("--out", help="PNG to write (default: DIR/sheet.png)")
    p.add_argument("--n", type=int, default=24, help="images on the sheet (spread evenly)")
    p.add_argument("--cols", type=int, default=6)
    p.add_argument("--title")

    p = _add(sub, "train", "i2j.train:cli", "train an image-to-joint model")
    p.add_argument("--data", required=True, help="data-set folder")
    p.add_argument("--out", required=True, help="checkpoint to write (.pt)")
    p.add_argument("--arch", default="fast", help="fast (default) | vgg16 | a comparison backbone")
    p.add_argument("--weights", help="local VGG-16 ImageNet weights file (torchvision layout) for --arch vgg16")
    p.add_argument("--preset", default="default", help="default | paper")
    p.add_argument("--epochs", type=int)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--train-range", help="samples to train on, as START:STOP (0-based, STOP exclusive)")
    p.add_argument("--val-range", help="samples to validate on, as START:STOP")
    p.add_argument("--resume", action="store_true", help="resume from the checkpoint's training state")
    p.add_argument("--batch-size", type=int, help="samples per step (default: the preset's)")
    p.add_argument("--lr", type=float, help="learning rate of the first stage (default: the preset's)")
    p.add_argument("--augment", help="'all', 'none' or a comma list of perturbations (default: the preset's)")
    p.add_argument("--halflife", type=float, help="recency weighting half-life in samples (0: uniform)")
    p.add_argument("--input", help="input size WIDTHxHEIGHT (default: the architecture's)")
    p.add_argument("--crop", help="crop X0,Y0,X1,Y1 as fractions of the frame (default: whole frame)")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--labels", choices=["label", "true"], help="train on the commanded labels (default) or the true values (simulation)")
    p.add_argument("--forward-block", type=int, help="drift extrapolation: fit the drift over the newest N training samples on a forward split (0: off)")
    p.add_argument("--forward-correction", choices=["line", "sides"], help="with --forward-block, the drift fitted there: line (default: gain and offset) or sides (an offset each side of a split: each tendon drifts on its own)")
    p.add_argument("--forward-sigma", choices=["next", "cross", "in-sample"], help="with --forward-block, which residuals of the corrected reading fit σ: next (default: the line of the block before judged on the newest block, one more training), cross (the block's halves cross-fitted), in-sample (optimistic)")
    p.add_argument("--value-loss", choices=["mse", "beta_nll"], help="mse (default): value by MSE, σ by an NLL on the detached value; beta_nll: both by the β-NLL (β 0.5), which turns down samples the image cannot resolve (tendon slack)")
    p.add_argument("--dropout", type=float, help="fast: dropout before the output layer, in [0, 1) (default 0.2; docs/sensor.md compares 0)")
    p.add_argument("--value-map", type=int, metavar="KNOTS", help="correct each joint's reading by a monotone map fitted on the validation set (KNOTS knots, e.g. 20; 0: off): removes the network's systematic compression of the reading")
    p.add_argument("--slack", action="append", metavar="JOINT=LO:HI[,LO:HI]", help="stretches of a joint (rad; -inf/inf allowed) where the picture does not change, or 'sim' for the simulated arm's; the network learns the visible coordinate and the value map (needs --value-map) maps it back; repeat per joint")
    p.add_argument("--sigma-bins", type=int, help="calibrate σ per band of the predicted value too, N equal-count bands of the validation set (0: one scale per joint)")
    p.add_argument("--jitter", type=float, help="strength of the photometric/shift jitter (0: off; default: the preset's)")
    p.add_argument("--members", type=int, help="members of --arch fast_ensemble (default 3)")

    p = _add(sub, "evaluate", "i2j.evaluate:cli", "evaluate a model on a data set (the paper's whole evaluation)")
    p.add_argument("--model", required=True, help="checkpoint path or shipped name (sim, ccr-real)")
    p.add_argument("--data", required=True, help="data-set folder")
    p.add_argument("--range", dest="eval_range", help="samples to evaluate, as START:STOP")
    p.add_argument("--perturb", help="'all' or a comma list of perturbations to evaluate under")
    p.add_argument("--kfold", type=int, help="k-fold cross-validation without shuffling (the paper: 10)")
    p.add_argument("--report", help="folder for the report (PNG figures, JSON, Markdown)")
    p.add_argument("--compare-augmented", action="store_true",
                   help="robustness table: train the recipe with and without the perturbations as augmentation")
    p.add_argument("--backbones", help="backbone table: 'all' or a comma list of architectures to train and compare")
    p.add_argument("--train-range", help="samples the comparison models train on, as START:STOP "
                   "(default: all outside --range)")
    p.add_argument("--train-epochs", type=int, help="epochs of each model trained by --kfold, --compare-augmented, "
                   "--backbones (default: the model's recipe)")
    p.add_argument("--truth", choices=["label", "true"], default="label",
                   help="score against the labels (commanded values, the paper's) or the true values (simulation)")
    p.add_argument("--batch", type=int, default=32, help="images per forward pass (default 32)")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbations (and of trainings)")
    p.add_argument("--kfold-range", help="samples the k-fold cross-validation runs over, as START:STOP (default: --range)")

    p = _add(sub, "adapt", "i2j.adapt:cli", "session adaptation from a few labelled frames")
    p.add_argument("--model", required=True, help="checkpoint path or shipped name")
    p.add_argument("--data", required=True, help="data-set folder of today's labelled frames")
    p.add_argument("--range", dest="adapt_range", help="samples to adapt on, as START:STOP")
    p.add_argument("--out", required=True, help="adapted checkpoint to write (.pt)")
    p.add_argument("--correction", choices=["sides", "line"],
                   help="per joint: an offset each side of a split (default: each tendon drifts on its own) "
                        "or one gain and offset ('line')")
    p.add_argument("--head-steps", type=int, help="fine-tune steps of the head after the correction (default 0)")
    p.add_argument("--full-steps", type=int, help="fine-tune steps of every weight before the correction (default 0)")

    p = _add(sub, "coupled-map", "i2j.coupled_map:cli",
             "correct a joint's reading by two joints' readings, fitted on held-out labelled frames")
    p.add_argument("--model", required=True, help="checkpoint path or shipped name")
    p.add_argument("--data", required=True, help="data-set folder of labelled frames the model was not trained on")
    p.add_argument("--range", dest="map_range", help="samples to fit on, as START:STOP (default: all)")
    p.add_argument("--out", required=True, help="checkpoint to write (.pt)")
    p.add_argument("--joint", action="append", help="NAME[:OTHER]: correct NAME by OTHER's reading (repeatable; "
                   "default: each joint of a 2-joint model by the other)")
    p.add_argument("--truth", choices=["auto", "true", "label"], default="auto",
                   help="fit to the true values (simulation) or the labels (default: true where every frame has them)")
    p.add_argument("--other-knots", type=int, help="knots across the other joint's readings (default 10)")
    p.add_argument("--spacing", type=float, help="knot spacing across the joint's own readings, rad (default 0.25)")
    p.add_argument("--smooth", type=float, help="neighbour-difference penalty (default 3)")
    p.add_argument("--max-error", type=float, help="leave out frames read worse than this, rad (default 0.3)")

    p = _add(sub, "servo", "controller.demo:cli_servo", "drive joints to a target using only the camera")
    p.add_argument("--rig", required=True, help="rig file (TOML) or 'sim'")
    p.add_argument("--model", required=True, help="checkpoint path or shipped name")
    p.add_argument("--target", required=True, help="NAME=Q[,NAME=Q] in rad")
    p.add_argument("--record", help="Rerun recording to write (.rrd)")
    p.add_argument("--calib", help="calibration file (CALIB.toml) to load")
    p.add_argument("--timeout", type=float, default=10.0, help="give up after this many seconds (default 10)")

    p = _add(sub, "calibrate", "controller.calibrate:cli", "sensorless servo calibration")
    p.add_argument("--rig", required=True, help="rig file (TOML) or 'sim'")
    p.add_argument("--model", required=True, help="checkpoint path or shipped name")
    p.add_argument("--out", required=True, help="CALIB.toml to write")
    p.add_argument("--report", help="folder for plots, the raw records and summary.json")
    p.add_argument("--joints", help="comma list of joints to calibrate (default: every joint the model measures)")
    p.add_argument("--span", help="command window to keep the excitation in, as LO:HI (rad; write --span=-1.2:-0.9 for a negative LO)")
    p.add_argument("--sigma-max", type=float, default=0.15, help="frames with a larger sensor σ are left out (rad)")
    p.add_argument("--n-boot", type=int, default=30, help="bootstrap refits for the uncertainties (default 30)")
    p.add_argument("--seed", type=int, default=0)

    p = _add(sub, "replay", "controller.replay:cli", "replay a logged run offline")
    p.add_argument("recording", help="RUN.rrd")
    p.add_argument("--model", help="re-run the sensor with this model (default: the recorded readings)")
    p.add_argument("--report", help="folder for the report (plots, summary.json, README.md)")
    p.add_argument("--rig", default="sim", help="rig file (TOML) or 'sim' the run was made on (limits, plants)")
    p.add_argument("--calib", help="calibration file (CALIB.toml) for the replayed filter and loop")

    r = sub.add_parser("rig", help="check and move a rig", description="check and move a rig")
    rsub = r.add_subparsers(dest="rig_command", metavar="ACTION")
    rsub.required = True
    p = _add(rsub, "check", "rig.tools:cli_check", "find and report every part of a rig")
    p.add_argument("--rig", required=True, help="rig file (TOML) or 'sim'")
    p = _add(rsub, "move", "rig.tools:cli_move", "move one joint open loop, within its limits")
    p.add_argument("--rig", required=True, help="rig file (TOML) or 'sim'")
    p.add_argument("--joint", required=True)
    p.add_argument("--q", type=float, required=True, help="joint target, rad")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the joint to arrive (default 5)")
    p.add_argument("--hold", action="store_true", help="leave torque on at exit (default: torque off)")

    p = _add(sub, "bench", None, "benchmarks: sim | sensor | filter | loop | replay | all")
    p.add_argument("what", choices=["sim", "sensor", "filter", "loop", "replay", "all"])
    p.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run, not a figure to report)")
    p.add_argument("--model", help="model for sensor/loop/replay benches (default: the shipped sim model)")
    p.add_argument("--calib", help="loop: also run with this CALIB.toml, side by side with the uncalibrated loop")
    p.add_argument("--calibrate", action="store_true", help="loop: first calibrate the simulated rig sensorlessly with the same model (i2j calibrate), then run with and without that calibration side by side")
    p.add_argument("--rig", help="loop: 'sim' (default) or a rig file whose servos and camera are simulated; its joints' sim keys are the imperfections injected (e.g. examples/rigs/sim_injected.toml)")
    p.add_argument("--seed", type=int, default=0)
    return ap


# --------------------------------------------------------------------------------------------
# Running.


class _NotBuilt(Exception):
    pass


def _resolve(handler: str | Callable) -> Callable:
    if callable(handler):
        return handler
    mod_name, func = handler.split(":")
    try:
        mod = importlib.import_module(mod_name)
    except ModuleNotFoundError as e:
        if e.name and (mod_name == e.name or mod_name.startswith(e.name + ".")):
            raise _NotBuilt(f"{NOT_BUILT} ({mod_name} does not exist in this version)") from None
        raise
    fn = getattr(mod, func, None)
    if fn is None:
        raise _NotBuilt(f"{NOT_BUILT} ({mod_name}.{func} does not exist in this version)")
    return fn


def _call(handler: str | Callable, args: argparse.Namespace) -> Any:
    return _resolve(handler)(args)


def _finite(obj: Any) -> Any:
    """JSON has no NaN: write non-finite floats as null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalars
        try:
            return _finite(obj.item())
        except (TypeError, ValueError):
            pass
    return obj


def _print_text(obj: Any, indent: int = 0) -> None:
    pad = "  " * indent
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, dict) or (isinstance(v, list) and v and isinstance(v[0], dict)):
                print(f"{pad}{k}:")
                _print_text(v, indent + 1)
            else:
                print(f"{pad}{k}: {_fmt(v)}")
    elif isinstance(obj, list):
        for v in obj:
            _print_text(v, indent)
            print(f"{pad}--")
    else:
        print(f"{pad}{_fmt(obj)}")


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not hasattr(args, "json"):
        args.json = False
    command = " ".join(x for x in (args.command, getattr(args, "dataset_command", None),
                                   getattr(args, "rig_command", None), getattr(args, "what", None)) if x)
    handler = args.handler
    if args.command == "bench":
        handler = _bench_all if args.what == "all" else BENCH[args.what]
    try:
        summary = _call(handler, args)
    except _NotBuilt as e:
        print(f"i2j {command}: {e}", file=sys.stderr)
        return 2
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
            print(json.dumps(_finite(summary), indent=None, sort_keys=False))
        elif not printed:
            _print_text(_finite(summary))
    elif isinstance(summary, int):
        code = summary
    return code


def entry() -> None:  # console script
    sys.exit(main())


if __name__ == "__main__":
    entry()
