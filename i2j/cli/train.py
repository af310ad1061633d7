"""``i2j train``: train an image-to-joint model from a named recipe (``--preset``), options on top."""

from __future__ import annotations

import argparse
from typing import Any

from i2j.cli.common import add_command



def register(sub) -> None:
    from i2j.learn.presets import PRESETS  # the table alone: no torch

    p = add_command(sub, "train", train, "train an image-to-joint model")
    p.add_argument("--data", required=True, help="data-set folder")
    p.add_argument("--out", required=True, help="checkpoint to write (.pt)")
    p.add_argument("--preset", default="default", choices=list(PRESETS),
                   help="the recipe: default (ours) | paper (VGG-16, the paper's) | ccr-real | sim (the shipped "
                        "models') | ccr-robust | ccr-plain | knn | knn-trim | baseline (docs/sensor.md); the options "
                        "below override it")
    p.add_argument("--arch", help="fast | vgg16 | fast_ensemble | a comparison backbone | knn (nearest neighbours; "
                                  "the knn preset's options unless --preset names another knn preset) "
                                  "(default: the preset's)")
    p.add_argument("--weights", help="local VGG-16 ImageNet weights file (torchvision layout) for --arch vgg16")
    p.add_argument("--epochs", type=int, help="epochs, both stages together (default: the preset's)")
    p.add_argument("--seed", type=int, help="seed (default: the preset's, 0)")
    p.add_argument("--train-range", help="samples to train on, as START:STOP (0-based, STOP exclusive)")
    p.add_argument("--val-range", help="samples to validate on, as START:STOP")
    p.add_argument("--resume", action="store_true", help="resume from the checkpoint's training state")
    p.add_argument("--pretrain", type=int, metavar="EPOCHS", help="with a windowed preset (e.g. ccr-real): first train "
                   "this many epochs on every --train-range sample whose labels lie in the window's range, then the "
                   "window from those weights (0: off; default: the preset's)")
    p.add_argument("--init", metavar="CKPT", help="start from this checkpoint's network weights (pre-training, e.g. "
                                                  "on the simulated rig): the same architecture, joints and input size")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: the preset's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    a = p.add_argument_group("advanced", "the recipe's knobs, one by one (default: the preset's)")
    a.add_argument("--batch-size", type=int, help="samples per step")
    a.add_argument("--lr", type=float, help="learning rate of the first stage")
    a.add_argument("--augment", help="'all', 'none' or a comma list of perturbations")
    a.add_argument("--augment-p", type=float, help="probability that a training sample gets one of the --augment perturbations")
    a.add_argument("--exposure", type=float, help="train on exposure changes up to this tone-curve power, applied to the whole frame before the resize (e.g. 6: powers 1/6 to 6; the paper's gamma 0.2 is the power 5; 0: off)")
    a.add_argument("--exposure-p", type=float, help="probability that a training step sees one of a sample's two exposure copies (default 0.5)")
    a.add_argument("--halflife", type=float, help="recency weighting half-life in samples (0: uniform)")
    a.add_argument("--input", help="input size WIDTHxHEIGHT (default: the preset's, else the architecture's)")
    a.add_argument("--crop", help="crop X0,Y0,X1,Y1 as fractions of the frame (default: the preset's, else whole frame)")
    a.add_argument("--equalize", choices=["none", "rank", "gamma"], help="intensity map of the input, fitted to each image: none (/ 255), rank (each channel's ranks) or gamma (each channel's median put at 0.5; the paper's gamma change leaves it nearly unchanged)")
    a.add_argument("--labels", choices=["label", "true"], help="train on the commanded labels (default) or the true values (simulation)")
    a.add_argument("--forward-block", type=int, help="drift extrapolation: fit the drift over the newest N training samples on a forward split (0: off)")
    a.add_argument("--forward-correction", choices=["line", "sides"], help="with --forward-block, the drift fitted there: line (default: gain and offset) or sides (an offset each side of a split: each tendon drifts on its own)")
    a.add_argument("--forward-sigma", choices=["next", "cross", "in-sample"], help="with --forward-block, which residuals of the corrected reading fit σ: next (default: the line of the block before judged on the newest block, one more training), cross (the block's halves cross-fitted), in-sample (optimistic)")
    a.add_argument("--value-loss", choices=["mse", "beta_nll"], help="mse (default): value by MSE, σ by an NLL on the detached value; beta_nll: both by the β-NLL (β 0.5), which turns down samples the image cannot resolve (tendon slack)")
    a.add_argument("--dropout", type=float, help="fast: dropout before the output layer, in [0, 1) (default 0.2; docs/sensor.md compares 0)")
    a.add_argument("--value-map", type=int, metavar="KNOTS", help="correct each joint's reading by a monotone map fitted on the validation set (KNOTS knots, e.g. 20; 0: off): removes the network's systematic compression of the reading")
    a.add_argument("--slack", action="append", metavar="JOINT=LO:HI[,LO:HI]", help="stretches of a joint (rad; -inf/inf allowed) where the picture does not change, or 'sim' for the simulated arm's; the network learns the visible coordinate and the value map (needs --value-map) maps it back; repeat per joint")
    a.add_argument("--sigma-bins", type=int, help="calibrate σ per band of the predicted value too, N equal-count bands of the validation set (0: one scale per joint)")
    a.add_argument("--jitter", type=float, help="strength of the photometric/shift jitter (0: off)")
    a.add_argument("--members", type=int, help="members of --arch fast_ensemble (default 3)")
    a.add_argument("--ensemble-sigma", choices=["spread", "both"], help="σ of --arch fast_ensemble: spread (default: the members' spread) or both (the spread and the members' own σ)")


def _size(text: str) -> tuple[int, int]:
    from i2j.errors import TrainError

    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise TrainError(f"--input {text!r} is not WIDTHxHEIGHT (e.g. 128x96)") from None


def _overrides(args: argparse.Namespace, joints: list[str], preset_options: dict) -> dict[str, Any]:
    """The TrainConfig fields the options set (those not given keep the preset's)."""
    from i2j.errors import TrainError
    from i2j.learn.slack_fit import parse_slack
    from i2j.sensor.models import canonical_arch

    over: dict[str, Any] = {}
    if args.arch:
        over["arch"] = "knn" if args.arch.lower() == "knn" else canonical_arch(args.arch)
    for k in ("epochs", "seed", "weights", "batch_size", "lr", "threads", "labels", "forward_block", "forward_sigma",
              "forward_correction", "jitter", "sigma_bins", "value_loss", "value_map", "augment_p", "init",
              "exposure", "exposure_p"):
        if getattr(args, k, None) is not None:
            over[k] = getattr(args, k)
    if getattr(args, "slack", None):
        over["slack"] = {n: [list(z) for z in zs] for n, zs in parse_slack(args.slack, joints).items()}
    if getattr(args, "augment", None) is not None:
        over["augment"] = [] if args.augment in ("", "none") else (None if args.augment == "all" else args.augment.split(","))
    if getattr(args, "seed", None) is not None and args.seed < 0:
        raise TrainError(f"--seed {args.seed}: give an integer ≥ 0")
    if getattr(args, "augment_p", None) is not None and not 0.0 <= args.augment_p <= 1.0:
        raise TrainError(f"--augment-p {args.augment_p}: give a probability in [0, 1]")
    if getattr(args, "halflife", None) is not None:
        over["recency_halflife"] = None if args.halflife <= 0 else args.halflife
    if getattr(args, "members", None) is not None:
        over["model_options"] = {**preset_options, "members": int(args.members)}
    if getattr(args, "ensemble_sigma", None) is not None:
        over["model_options"] = {**over.get("model_options", preset_options), "sigma": args.ensemble_sigma}
    if getattr(args, "dropout", None) is not None:
        if not 0.0 <= args.dropout < 1.0:
            raise TrainError(f"--dropout {args.dropout}: give a probability in [0, 1)")
        over["model_options"] = {**over.get("model_options", preset_options), "dropout": float(args.dropout)}
    return over


def _other_arch(args: argparse.Namespace, preset: str) -> bool:
    """Whether ``--arch`` names another architecture than the preset's."""
    from i2j.learn.presets import PRESETS
    from i2j.sensor.models import canonical_arch

    if not args.arch or args.arch.lower() == "knn":
        return False
    return canonical_arch(args.arch) != (PRESETS.get(preset) or {}).get("arch", "fast")


def train_config(args: argparse.Namespace, joints: list[str]):
    """The :class:`i2j.learn.train.TrainConfig` that ``i2j train`` runs with these options on a data
    set of ``joints``: the preset, the options on top."""
    from i2j.errors import TrainError
    from i2j.learn.presets import PRESETS
    from i2j.learn.train import TrainConfig
    from i2j.sensor.models import default_preprocess
    from i2j.sensor.preprocess import Preprocess

    preset = args.preset or "default"
    other = _other_arch(args, preset)  # the preset's model options are its own architecture's (members)
    over = _overrides(args, joints, {} if other else dict((PRESETS.get(preset) or {}).get("model_options") or {}))
    if other:
        over.setdefault("model_options", {})
    cfg = TrainConfig.from_preset(preset, joints=joints, **over)
    if getattr(args, "exposure_p", None) is not None and not cfg.exposure and cfg.arch != "knn":
        raise TrainError(f"--exposure-p is the share of steps that see an exposure copy; preset {preset!r} makes none: "
                         "give --exposure E too (e.g. 6)")
    if getattr(args, "dropout", None) is not None and cfg.arch not in ("fast", "fast_ensemble"):
        raise TrainError(f"--dropout is an option of the fast models, not of --arch {cfg.arch}")
    for flag in ("members", "ensemble_sigma"):
        if getattr(args, flag, None) is not None and cfg.arch != "fast_ensemble":
            raise TrainError(f"--{flag.replace('_', '-')} is an option of --arch fast_ensemble, not of --arch {cfg.arch}")
    if cfg.arch == "knn":
        return _knn_features(cfg, args)
    if getattr(args, "input", None) or getattr(args, "crop", None) or getattr(args, "equalize", None):
        base = dict(cfg.input) if cfg.input else default_preprocess(cfg.arch).to_dict()
        if args.input:
            base["width"], base["height"] = _size(args.input)
        if args.crop:
            base["crop"] = _crop(args.crop)
        if getattr(args, "equalize", None):
            base["equalize"] = args.equalize
        cfg.input = Preprocess.from_dict(base).to_dict()
    return cfg


def _crop(text: str) -> list[float]:
    """``X0,Y0,X1,Y1`` → four fractions of the frame, or a TrainError naming ``--crop``."""
    from i2j.errors import TrainError
    try:
        crop = [float(v) for v in text.split(",")]
        assert len(crop) == 4
    except (ValueError, AssertionError):
        raise TrainError(f"--crop {text!r} is not X0,Y0,X1,Y1 (fractions of the frame)") from None
    return crop


def _knn_features(cfg, args: argparse.Namespace):
    """A nearest-neighbour recipe: ``cfg.model_options`` become its options (the preset's where it
    is a knn preset, else the ``knn`` preset's), with ``--input`` and ``--crop`` setting its
    thumbnail's size and crop (``features``); ``--equalize`` is refused (the features are zero-mean,
    unit-norm)."""
    from i2j.errors import TrainError
    from i2j.learn.presets import PRESETS

    if getattr(args, "equalize", None):
        raise TrainError("--equalize is an option of the network models; the nearest-neighbour reader's "
                         "features are already zero-mean and unit-norm (drop --equalize)")
    for flag in ("exposure", "exposure_p"):
        if getattr(args, flag, None) is not None:
            raise TrainError(f"--{flag.replace('_', '-')} trains a network on exposure changes; the nearest-neighbour "
                             "reader is not trained (drop it)")
    preset = PRESETS.get(cfg.preset) or {}
    options = dict((preset if preset.get("arch") == "knn" else PRESETS["knn"])["model_options"])
    if getattr(args, "input", None) or getattr(args, "crop", None):
        from i2j.learn.knn_fit import knn_options

        features = dict(knn_options(options)["features"])
        if args.input:
            features["size"] = list(_size(args.input))
        if args.crop:
            features["crop"] = _crop(args.crop)
        options["features"] = features
    cfg.model_options = options
    return cfg


def train(args: argparse.Namespace) -> dict:
    from i2j.learn.data import index_ranges, parse_range
    from i2j.learn.presets import PRESETS, data_options
    from i2j.learn.recipe import WindowFit, train_preset
    from rig.dataset import Dataset

    ds = Dataset(args.data)
    n = len(ds)
    tr = parse_range(args.train_range, n, "--train-range")
    va = parse_range(args.val_range, n, "--val-range")
    if tr is None:
        held = set(va or [])
        tr = [i for i in range(n) if i not in held]
    cfg = train_config(args, list(ds.joints))
    how = data_options(cfg.preset) | ({} if getattr(args, "pretrain", None) is None else {"pretrain": int(args.pretrain)})
    res = train_preset(ds, tr, va, cfg, WindowFit(**how), args.out,
                       progress=not getattr(args, "no_progress", False), resume=args.resume)
    return {"checkpoint": str(res.checkpoint_path), "arch": cfg.arch, "preset": cfg.preset, "epochs": len(res.history),
            "train_range": index_ranges(tr), "val_range": index_ranges(va or []), "seconds": round(res.seconds, 1),
            "joints": {j: {"val_mae": c.get("mae"), "sigma_scale": c["sigma_scale"], "cover_2s": c.get("cover_2s"),
                           "sigma_on": c.get("on")} for j, c in res.calibration.items()}}
