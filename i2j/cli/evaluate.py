"""``i2j evaluate``: a model on a data set — the user's evaluation (clean and perturbed, k-fold,
a report) and, apart, the paper's experiments that train new models (robustness with
augmentation, the backbone table)."""

from __future__ import annotations

import argparse
import sys

from i2j.cli.common import add_command


def register(sub) -> None:
    p = add_command(sub, "evaluate", evaluate, "evaluate a model on a data set (the paper's whole evaluation)")
    p.add_argument("--model", required=True, help="checkpoint path or shipped name (sim, ccr-real)")
    p.add_argument("--data", required=True, help="data-set folder")
    p.add_argument("--range", dest="eval_range", help="samples to evaluate, as START:STOP")
    p.add_argument("--perturb", help="'all' or a comma list of perturbations to evaluate under")
    p.add_argument("--kfold", type=int, help="k-fold cross-validation without shuffling (the paper: 10)")
    p.add_argument("--report", help="folder for the report (PNG figures, JSON, Markdown)")
    p.add_argument("--truth", choices=["label", "true"], default="label",
                   help="score against the labels (commanded values, the paper's) or the true values (simulation)")
    p.add_argument("--batch", type=int, default=32, help="images per forward pass (default 32)")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbations (and of trainings)")
    x = p.add_argument_group("paper experiments", "train new models with the evaluated model's recipe")
    x.add_argument("--compare-augmented", action="store_true",
                   help="robustness table: train the recipe with and without the perturbations as augmentation")
    x.add_argument("--backbones", help="backbone table: 'all' or a comma list of architectures to train and compare")
    x.add_argument("--train-range", help="samples the comparison models train on, as START:STOP "
                   "(default: all outside --range)")
    x.add_argument("--train-epochs", type=int, help="epochs of each model trained by --kfold, --compare-augmented, "
                   "--backbones (default: the model's recipe)")
    x.add_argument("--kfold-range", help="samples the k-fold cross-validation runs over, as START:STOP (default: --range)")


def evaluate(args: argparse.Namespace) -> dict:
    """``i2j evaluate``: see ``i2j evaluate --help``."""
    from i2j.evaluate.evaluation import base_config, evaluate as run_evaluation, kfold, load_sensor, print_summary
    from i2j.learn.data import parse_range
    from i2j.perturb import PERTURBATIONS, parse_names
    from pathlib import Path
    from rig.dataset import Dataset

    progress = not getattr(args, "json", False) or sys.stderr.isatty()
    progress = not getattr(args, "quiet", False) and progress
    ds = Dataset(args.data)
    sensor = load_sensor(args.model)
    n = len(ds)
    idx = parse_range(args.eval_range, n, "--range") or list(range(n))
    report_dir = Path(args.report) if getattr(args, "report", None) else None
    names = parse_names(args.perturb) if args.perturb else (list(PERTURBATIONS) if report_dir else [])
    batch = int(getattr(args, "batch", None) or 32)
    seed = int(getattr(args, "seed", None) or 0)
    truth = getattr(args, "truth", None) or "label"

    summary = run_evaluation(sensor, ds, idx, perturb=names, batch=batch, seed=seed, truth=truth,
                             progress=progress, keep_predictions=report_dir is not None)
    summary = {"model": str(args.model), "arch": getattr(sensor, "arch", None), "data": str(ds.root), **summary}
    preds = summary.pop("predictions", None)

    epochs = getattr(args, "train_epochs", None)
    want_train = bool(args.kfold) or bool(getattr(args, "compare_augmented", False)) or bool(getattr(args, "backbones", None))
    config = base_config(sensor, epochs=epochs, seed=seed) if want_train else None
    models_dir = report_dir / "models" if report_dir is not None else None
    kw = dict(out_dir=models_dir, batch=batch, truth=truth, progress=progress)
    if args.kfold:
        kidx = parse_range(getattr(args, "kfold_range", None), n, "--kfold-range") or idx
        summary["kfold"] = kfold(ds, kidx, int(args.kfold), config, **kw)
    summary.update(_paper_experiments(args, ds, idx, config, names or PERTURBATIONS, kw))
    if report_dir is not None:
        from i2j.evaluate.report import write_report

        summary["report"] = str(report_dir)
        summary["files"] = write_report(report_dir, summary, sensor, ds, idx, preds)
    if not getattr(args, "json", False):
        print_summary(summary)
        summary["_printed"] = True
    return summary


def _paper_experiments(args: argparse.Namespace, ds, idx: list[int], config, perturbations, kw: dict) -> dict:
    """``--compare-augmented`` / ``--backbones``: models trained on ``--train-range``, tested on ``idx``."""
    if not (getattr(args, "compare_augmented", False) or getattr(args, "backbones", None)):
        return {}
    from i2j.errors import EvaluationError
    from i2j.evaluate.paper import backbone_list, compare_augmented, compare_backbones
    from i2j.learn.data import parse_range

    n = len(ds)
    train_idx = parse_range(getattr(args, "train_range", None), n, "--train-range")
    if train_idx is None:
        rest = sorted(set(range(n)) - set(idx))
        if len(rest) < 3:
            raise EvaluationError("--compare-augmented / --backbones train new models: give --train-range "
                                  "(disjoint from --range, which they are tested on)")
        train_idx = rest
    if set(train_idx) & set(idx):
        raise EvaluationError("--train-range overlaps --range: the models would be tested on what they trained on")
    out = {}
    if getattr(args, "compare_augmented", False):
        out["augmentation"] = compare_augmented(ds, train_idx, idx, config, perturbations=perturbations, **kw)
    if getattr(args, "backbones", None):
        out["backbones"] = compare_backbones(ds, train_idx, idx, config, backbone_list(args.backbones), **kw)
    return out
