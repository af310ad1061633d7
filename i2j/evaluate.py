"""Evaluation of a joint sensor: the paper's whole evaluation, on any data set.

- :func:`evaluate`: a sensor on samples of a data set, clean and under the paper's
  perturbations (:mod:`i2j.perturb`), with the paper's metrics per joint (:mod:`i2j.metrics`).
- :func:`kfold`: k-fold cross-validation without shuffling (the paper: 10), one model trained
  per fold through :func:`i2j.train.train`.
- :func:`compare_augmented`: the robustness table for a model trained with the perturbations as
  augmentation beside one trained without.
- :func:`compare_backbones`: the paper's backbone table; backbones that cannot be built here
  (torchvision missing) are rows that say so.
- :func:`cli`: ``i2j evaluate``; with ``--report DIR`` it writes every table and figure
  (:mod:`i2j.report`).

Angles in rad, times in s. Perturbed images are drawn from
``np.random.default_rng([seed, perturbation number, sample index])``, so a figure does not
depend on the batch size or on which other perturbations ran.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from i2j.metrics import error_histogram, kfold_indices, overall, per_joint
from i2j.perturb import PERTURBATIONS, parse_names, perturb as apply_perturbation
from rig.errors import I2JError

CLEAN = "clean"

# What the paper reports (CRV 2024), for the report's side-by-side tables.
PAPER = {
    "test_mse": 0.008,  # rad²
    "lt_0.05": 0.40,  # share of errors < 0.05 rad
    "gt_0.15": 0.10,  # share of errors > 0.15 rad
    "kfold_mae": (0.03, 0.04),  # rad, range over the 10 folds
    "perturbed_mae_below": 0.4,  # rad, every perturbation
    "seconds_per_image": 0.7,  # RTX 3060
    "backbones_test_mse": {  # rad²
        "inception_v3": 0.0286,
        "densenet201": 0.0106,
        "densenet121": 0.0198,
        "efficientnet_b0": 4.12,
        "mobilenet_v2": 0.0592,
    },
}
# The paper's backbones, then ours; the order of the backbone table.
BACKBONE_ORDER = ("inception_v3", "densenet201", "densenet121", "efficientnet_b0", "mobilenet_v2", "vgg16", "fast")


class EvaluationError(I2JError, ValueError):
    """An evaluation that cannot run as asked: joints missing from the data, empty ranges, bad flags."""

    exit_code = 2


# ------------------------------------------------------------------------------------------
# Predictions.


def _joint_columns(sensor_joints: Sequence[str], ds_joints: Sequence[str], where: str) -> list[int]:
    missing = [j for j in sensor_joints if j not in ds_joints]
    if missing:
        raise EvaluationError(
            f"the model reads joints {list(sensor_joints)} but {where} has {list(ds_joints)} "
            f"(missing: {', '.join(missing)}); evaluate on a data set of the same rig"
        )
    return [list(ds_joints).index(j) for j in sensor_joints]


def truth_of(ds, indices: Sequence[int], joints: Sequence[str], truth: str = "label") -> np.ndarray:
    """Reference values ``[N, J]`` rad of ``indices`` for ``joints``: the labels (commanded values,
    as the paper scores), or with ``truth="true"`` the true values (simulation; NaN where unknown)."""
    if truth not in ("label", "true"):
        raise EvaluationError(f"truth {truth!r}: use 'label' (the commanded value, the paper's) or 'true'")
    cols = _joint_columns(joints, ds.joints, str(getattr(ds, "root", "the data set")))
    y = ds.labels(true=(truth == "true"))
    idx = np.asarray(list(indices), dtype=np.int64)
    if truth == "true" and not np.isfinite(y[idx][:, cols]).any():
        raise EvaluationError(f"{getattr(ds, 'root', 'the data set')} has no true values (a real rig's): "
                              "evaluate against the labels (--truth label)")
    return y[idx][:, cols]


def _progress(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="img", file=sys.stderr, leave=False)


def predict_conditions(sensor, ds, indices: Sequence[int], conditions: Sequence[str | None] = (None,),
                       batch: int = 32, seed: int = 0, progress: bool = False) -> dict[str, dict[str, Any]]:
    """Predict every sample of ``indices`` under each condition (None: the clean image).

    Each image is read once and perturbed for every condition. Returns per condition name
    (``"clean"`` for None) ``{"pred": [N,J], "sigma": [N,J], "seconds": total predict time}``.
    """
    names = [CLEAN if c is None else c for c in conditions]
    for c in names:
        if c != CLEAN and c not in PERTURBATIONS:
            parse_names([c])  # raises the clear message
    idx = [int(i) for i in indices]
    out = {c: {"pred": [], "sigma": [], "seconds": 0.0} for c in names}
    bar = _progress(len(idx) * len(names), "evaluate", progress)
    try:
        for b0 in range(0, len(idx), batch):
            chunk = idx[b0 : b0 + batch]
            images = [ds.image(i) for i in chunk]
            for c in names:
                if c == CLEAN:
                    batch_imgs = images
                else:
                    k = PERTURBATIONS.index(c)
                    batch_imgs = [apply_perturbation(im, c, np.random.default_rng([seed, k, i]))
                                  for im, i in zip(images, chunk)]
                t0 = time.perf_counter()
                v, s = sensor.predict(batch_imgs)
                out[c]["seconds"] += time.perf_counter() - t0
                out[c]["pred"].append(np.asarray(v, dtype=np.float64))
                out[c]["sigma"].append(None if s is None else np.asarray(s, dtype=np.float64))
                if bar is not None:
                    bar.update(len(chunk))
    finally:
        if bar is not None:
            bar.close()
    j = len(sensor.joints)
    for c in names:
        preds = out[c]["pred"]
        sig = out[c]["sigma"]
        out[c]["pred"] = np.concatenate(preds) if preds else np.zeros((0, j))
        out[c]["sigma"] = None if (not sig or any(s is None for s in sig)) else np.concatenate(sig)
    return out


def _result(pred, sigma, truth, joints, seconds: float | None = None) -> dict[str, Any]:
    r: dict[str, Any] = {
        "count": int(len(pred)),
        "joints": per_joint(pred, sigma, truth, joints),
        "overall": overall(pred, sigma, truth),
    }
    if seconds is not None and len(pred):
        r["ms_per_image"] = 1000.0 * seconds / len(pred)
    return r


def evaluate(sensor, ds, indices: Iterable[int] | None = None, perturb: str | Sequence[str] | None = None,
             batch: int = 32, *, seed: int = 0, truth: str = "label", progress: bool = False,
             keep_predictions: bool = False) -> dict[str, Any]:
    """Evaluate ``sensor`` on samples ``indices`` (default: all) of the data set ``ds``.

    ``perturb``: None, ``"all"``, a name or a list of names of :data:`i2j.perturb.PERTURBATIONS`
    to evaluate under besides the clean images. ``truth``: ``"label"`` (the commanded value, as
    the paper scores) or ``"true"`` (simulation). Returns::

        {"count", "joints": {joint: {"mae", "mse", "max", "lt_0.05", "gt_0.15", "cover_1s",
         "cover_2s", ...}}, "overall": {...pooled over joints}, "ms_per_image",
         "perturbed": {name: {"count", "joints", "overall"}}   (when asked),
         "predictions": {condition: {"pred", "sigma", "truth"}}   (keep_predictions)}
    """
    idx = list(range(len(ds))) if indices is None else [int(i) for i in indices]
    if not idx:
        raise EvaluationError("nothing to evaluate: the range holds no samples")
    bad = [i for i in idx if not 0 <= i < len(ds)]
    if bad:
        raise EvaluationError(f"sample {bad[0]} is outside the data set's 0:{len(ds)}")
    names = parse_names(perturb) if not isinstance(perturb, str) or perturb else []
    joints = list(sensor.joints)
    y = truth_of(ds, idx, joints, truth)
    preds = predict_conditions(sensor, ds, idx, [None] + names, batch=batch, seed=seed, progress=progress)
    clean = preds[CLEAN]
    summary = _result(clean["pred"], clean["sigma"], y, joints, clean["seconds"])
    summary["truth"] = truth
    summary["range"] = [idx[0], idx[-1] + 1] if idx == list(range(idx[0], idx[-1] + 1)) else None
    if names:
        summary["perturbed"] = {c: _result(preds[c]["pred"], preds[c]["sigma"], y, joints) for c in names}
    if keep_predictions:
        summary["predictions"] = {c: {"pred": p["pred"], "sigma": p["sigma"], "truth": y} for c, p in preds.items()}
    return summary


# ------------------------------------------------------------------------------------------
# Experiments that train models (through NET's i2j.train).


def base_config(sensor=None, arch: str | None = None, epochs: int | None = None, seed: int | None = None,
                preset: str | None = None):
    """The training recipe to repeat: the sensor's own (from its checkpoint) when known, with
    ``epochs`` / ``seed`` / ``arch`` overridden; otherwise ``preset`` (default ``default``)."""
    from i2j.train import TrainConfig

    stored = None
    ck = _checkpoint_dict(sensor) if sensor is not None else None
    if ck and isinstance(ck.get("config"), dict) and preset is None:
        names = {f.name for f in fields(TrainConfig)}
        stored = {k: v for k, v in ck["config"].items() if k in names}
    cfg = TrainConfig(**stored) if stored else TrainConfig.from_preset(preset or "default")
    over = {}
    if arch is not None:
        over["arch"] = arch
    if epochs is not None:
        over["epochs"] = int(epochs)
    if seed is not None:
        over["seed"] = int(seed)
    if arch is not None and arch != cfg.arch:
        over["input"] = None  # the other architecture's own input size
        over["model_options"] = {}
        over["weights"] = None
    return replace(cfg, **over)


def _train(ds, train_idx, val_idx, config, out: Path | None, progress: bool):
    from i2j.train import train

    return train(ds, list(map(int, train_idx)), list(map(int, val_idx)), config,
                 out=None if out is None else str(out), progress=progress)


def split_train_val(train_idx: Sequence[int], val_share: float = 0.1) -> tuple[list[int], list[int]]:
    """The newest ``val_share`` of a (time-ordered) training range validates; the rest trains.

    The real rig drifts, so the honest validation is the latest block in time (DESIGN.md)."""
    t = [int(i) for i in train_idx]
    nv = max(1, int(round(len(t) * val_share)))
    if len(t) - nv < 2:
        raise EvaluationError(f"a training range of {len(t)} samples is too small to split into train and validation")
    return t[:-nv], t[-nv:]


def kfold(ds, indices: Sequence[int], k: int, config, *, out_dir: Path | None = None, batch: int = 32,
          truth: str = "label", progress: bool = False, keep_errors: bool = True) -> dict[str, Any]:
    """k-fold cross-validation without shuffling over ``indices`` (time order kept).

    Fold ``i`` tests; fold ``i − 1`` (the one before it in time, the last for ``i = 0``)
    validates (its residuals calibrate σ, so the test fold is never seen); the other ``k − 2``
    train — the paper's 8:1:1 at k = 10. Returns ``{"k", "folds": [{"fold", "test": [a, b],
    "count", "joints", "overall", "train_seconds"}], "mae": {"mean", "std", "min", "max"},
    "mse": {...}}`` (over folds, pooled joints), plus each fold's signed errors in
    ``"errors"`` (``keep_errors``) for the box plot.
    """
    idx = np.asarray([int(i) for i in indices], dtype=np.int64)
    if k < 3:
        raise EvaluationError(f"--kfold {k}: need at least 3 folds (one tests, one validates, the rest train)")
    folds = kfold_indices(len(idx), k)
    tests = [idx[te] for _, te in folds]
    rows, errors = [], []
    for i in range(k):
        test = tests[i]
        val = tests[(i - 1) % k]
        train_idx = np.concatenate([tests[j] for j in range(k) if j not in (i, (i - 1) % k)])
        if progress:
            print(f"k-fold: fold {i + 1}/{k}: train {len(train_idx)}, validate {len(val)}, test {len(test)} "
                  f"(samples {test[0]}:{test[-1] + 1})", file=sys.stderr)
        t0 = time.perf_counter()
        res = _train(ds, train_idx, val, config, None if out_dir is None else out_dir / f"fold{i:02d}.pt", progress)
        secs = time.perf_counter() - t0
        r = evaluate(res.sensor, ds, test, batch=batch, truth=truth, keep_predictions=True)
        p = r.pop("predictions")[CLEAN]
        prov = (getattr(res.sensor, "checkpoint", None) or {}).get("provenance") or {}
        r.update(fold=i, test=[int(test[0]), int(test[-1]) + 1], train_seconds=secs,
                 trained_on=prov.get("train_range"), validated_on=prov.get("val_range"),
                 history=list(res.history))
        rows.append(r)
        errors.append((p["pred"] - p["truth"]).tolist())
    mae = np.array([r["overall"]["mae"] for r in rows])
    mse = np.array([r["overall"]["mse"] for r in rows])
    stat = lambda a: {"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()), "max": float(a.max())}
    out: dict[str, Any] = {"k": int(k), "shuffle": False, "range": [int(idx[0]), int(idx[-1]) + 1],
                           "config": config.to_dict(), "folds": rows,
                           "mae": stat(mae), "mse": stat(mse)}
    if keep_errors:
        out["errors"] = errors
    return out


def compare_augmented(ds, train_idx: Sequence[int], test_idx: Sequence[int], config, *,
                      perturbations: Sequence[str] = PERTURBATIONS, out_dir: Path | None = None,
                      batch: int = 32, truth: str = "label", progress: bool = False) -> dict[str, Any]:
    """Train the same recipe without and with the perturbations as augmentation; evaluate both,
    clean and under each perturbation, on ``test_idx``. Returns ``{"without": summary,
    "with": summary, "train": [a, b], "test": [a, b]}``."""
    tr, va = split_train_val(train_idx)
    out: dict[str, Any] = {"train": [int(min(train_idx)), int(max(train_idx)) + 1],
                           "test": [int(min(test_idx)), int(max(test_idx)) + 1]}
    for key, aug in (("without", []), ("with", list(perturbations))):
        cfg = replace(config, augment=aug)
        if progress:
            print(f"robustness: training {'with' if aug else 'without'} augmentation", file=sys.stderr)
        t0 = time.perf_counter()
        res = _train(ds, tr, va, cfg, None if out_dir is None else out_dir / f"augment_{key}.pt", progress)
        s = evaluate(res.sensor, ds, test_idx, perturb=list(perturbations), batch=batch, truth=truth,
                     progress=progress)
        s["train_seconds"] = time.perf_counter() - t0
        s["augment"] = aug
        out[key] = s
    return out


def backbone_config(arch: str, config):
    """The recipe of the backbone table for ``arch``: the paper's preset (Adam 1e-4 then 1e-5, batch
    16, MSE) for the paper's networks, our ``default`` preset for ``fast``; ``config``'s epochs
    and seed for all, each architecture at its own input size. A VGG-16 weights file in
    ``config`` is kept for vgg16 only (it fits nothing else)."""
    from i2j.train import TrainConfig

    preset = "default" if arch == "fast" else "paper"
    return TrainConfig.from_preset(preset, arch=arch, epochs=config.epochs, seed=config.seed,
                                   weights=config.weights if arch == "vgg16" else None,
                                   threads=config.threads)


def compare_backbones(ds, train_idx: Sequence[int], test_idx: Sequence[int], config,
                      archs: Sequence[str] = BACKBONE_ORDER, *, out_dir: Path | None = None, batch: int = 32,
                      truth: str = "label", progress: bool = False) -> dict[str, Any]:
    """Train the recipe with each architecture on ``train_idx`` and evaluate on ``test_idx``.

    An architecture that cannot be built here (its package missing) is a row with
    ``"available": False`` and the message saying what to install. Returns
    ``{"rows": {arch: {"available", "test_mse", "test_mae", "paper_test_mse", ...}}}``."""
    from i2j.errors import ArchitectureError

    tr, va = split_train_val(train_idx)
    rows: dict[str, Any] = {}
    for arch in archs:
        row: dict[str, Any] = {"paper_test_mse": PAPER["backbones_test_mse"].get(arch)}
        try:
            cfg = backbone_config(arch, config)
            if progress:
                print(f"backbones: training {arch}", file=sys.stderr)
            t0 = time.perf_counter()
            res = _train(ds, tr, va, cfg, None if out_dir is None else out_dir / f"backbone_{arch}.pt", progress)
            secs = time.perf_counter() - t0
        except ArchitectureError as e:
            row.update(available=False, error=str(e))
            rows[arch] = row
            continue
        s = evaluate(res.sensor, ds, test_idx, batch=batch, truth=truth)
        row.update(available=True, test_mse=s["overall"]["mse"], test_mae=s["overall"]["mae"],
                   joints=s["joints"], ms_per_image=s.get("ms_per_image"), train_seconds=secs,
                   epochs=cfg.epochs, pretrained=bool(cfg.weights))
        rows[arch] = row
    return {"rows": rows, "train": [int(min(train_idx)), int(max(train_idx)) + 1],
            "test": [int(min(test_idx)), int(max(test_idx)) + 1]}


# ------------------------------------------------------------------------------------------
# Sensor and checkpoint access.


def load_sensor(model: str):
    """A :class:`i2j.sensor.JointSensor` from a checkpoint path or a shipped model name."""
    from i2j.sensor import JointSensor

    return JointSensor.load(model)


def _checkpoint_dict(sensor) -> dict | None:
    for attr in ("checkpoint", "ckpt", "meta"):
        d = getattr(sensor, attr, None)
        if isinstance(d, dict) and ("history" in d or "config" in d):
            return d
    path = getattr(sensor, "path", None) or getattr(sensor, "checkpoint_path", None)
    if path:
        try:
            from i2j.checkpoint import read_checkpoint

            return read_checkpoint(path)
        except Exception:
            return None
    return None


def history_of(sensor) -> list[dict]:
    """Per-epoch training history carried by the sensor's checkpoint ([] when unknown)."""
    h = getattr(sensor, "history", None)
    if isinstance(h, list):
        return h
    d = _checkpoint_dict(sensor)
    return list(d.get("history") or []) if d else []


# ------------------------------------------------------------------------------------------
# The command line.


def _range(text: str | None, n: int, what: str) -> list[int] | None:
    from i2j.train import parse_range

    return parse_range(text, n, what)


def cli(args: argparse.Namespace) -> dict:
    """``i2j evaluate --model M --data DIR [--range A:B] [--perturb all|names] [--kfold K]
    [--report DIR] [--compare-augmented] [--backbones all|names] [--train-range A:B] [--kfold-range A:B]
    [--train-epochs N] [--truth label|true] [--batch N] [--seed S]``."""
    from rig.dataset import Dataset

    progress = not getattr(args, "json", False) or sys.stderr.isatty()
    progress = not getattr(args, "quiet", False) and progress
    ds = Dataset(args.data)
    sensor = load_sensor(args.model)
    n = len(ds)
    idx = _range(args.eval_range, n, "--range") or list(range(n))
    report_dir = Path(args.report) if getattr(args, "report", None) else None
    names = parse_names(args.perturb) if args.perturb else (list(PERTURBATIONS) if report_dir else [])
    batch = int(getattr(args, "batch", None) or 32)
    seed = int(getattr(args, "seed", None) or 0)
    truth = getattr(args, "truth", None) or "label"

    summary = evaluate(sensor, ds, idx, perturb=names, batch=batch, seed=seed, truth=truth,
                       progress=progress, keep_predictions=report_dir is not None)
    summary = {"model": str(args.model), "arch": getattr(sensor, "arch", None), "data": str(ds.root), **summary}
    preds = summary.pop("predictions", None)

    epochs = getattr(args, "train_epochs", None)
    want_train = bool(args.kfold) or bool(getattr(args, "compare_augmented", False)) or bool(getattr(args, "backbones", None))
    config = base_config(sensor, epochs=epochs, seed=seed) if want_train else None
    models_dir = report_dir / "models" if report_dir is not None else None
    if args.kfold:
        kidx = _range(getattr(args, "kfold_range", None), n, "--kfold-range") or idx
        summary["kfold"] = kfold(ds, kidx, int(args.kfold), config, out_dir=models_dir, batch=batch, truth=truth,
                                 progress=progress)
    if getattr(args, "compare_augmented", False) or getattr(args, "backbones", None):
        train_idx = _range(getattr(args, "train_range", None), n, "--train-range")
        if train_idx is None:
            rest = sorted(set(range(n)) - set(idx))
            if len(rest) < 3:
                raise EvaluationError("--compare-augmented / --backbones train new models: give --train-range "
                                      "(disjoint from --range, which they are tested on)")
            train_idx = rest
        if set(train_idx) & set(idx):
            raise EvaluationError("--train-range overlaps --range: the models would be tested on what they trained on")
        if getattr(args, "compare_augmented", False):
            summary["augmentation"] = compare_augmented(ds, train_idx, idx, config, perturbations=names or PERTURBATIONS,
                                                        out_dir=models_dir, batch=batch, truth=truth, progress=progress)
        if getattr(args, "backbones", None):
            archs = _backbone_list(args.backbones)
            summary["backbones"] = compare_backbones(ds, train_idx, idx, config, archs, out_dir=models_dir,
                                                     batch=batch, truth=truth, progress=progress)
    if report_dir is not None:
        from i2j.report import write_report

        summary["report"] = str(report_dir)
        summary["files"] = write_report(report_dir, summary, sensor, ds, idx, preds)
    if not getattr(args, "json", False):
        print_summary(summary)
        summary["_printed"] = True
    return summary


def print_summary(s: dict, file=None) -> None:
    """The readable face of a summary: one line per joint and condition."""
    f = file or sys.stdout

    def line(label: str, m: dict) -> str:
        cov = "" if m["cover_2s"] is None or (isinstance(m["cover_2s"], float) and math.isnan(m["cover_2s"])) \
            else f"  1σ {100 * m['cover_1s']:5.1f} %  2σ {100 * m['cover_2s']:5.1f} %"
        return (f"  {label:<14} MAE {m['mae']:.4f}  MSE {m['mse']:.4f}  max {m['max']:.3f}  "
                f"<0.05 {100 * m['lt_0.05']:5.1f} %  >0.15 {100 * m['gt_0.15']:5.1f} %{cov}")

    rng = s.get("range")
    print(f"{s.get('model')} ({s.get('arch')}) on {s.get('data')}: {s['count']} samples"
          f"{f' {rng[0]}:{rng[1]}' if rng else ''}, rad", file=f)
    for j, m in s["joints"].items():
        print(line(f"joint {j}", m), file=f)
    if s.get("ms_per_image") is not None:
        print(f"  {s['ms_per_image']:.2f} ms per image (batched)", file=f)
    if s.get("perturbed"):
        def maes(r):
            return "  ".join(f"{j} {m['mae']:.4f}" for j, m in r["joints"].items())

        print(f"  MAE per joint: {'clean':<10} {maes(s)}", file=f)
        for c, r in s["perturbed"].items():
            print(f"                 {c:<10} {maes(r)}", file=f)
    kf = s.get("kfold")
    if kf:
        print(f"  {kf['k']}-fold MAE {kf['mae']['mean']:.4f} ± {kf['mae']['std']:.4f} "
              f"(folds {kf['mae']['min']:.4f}–{kf['mae']['max']:.4f})", file=f)
    aug = s.get("augmentation")
    if aug:
        for key in ("without", "with"):
            worst = max([aug[key]["overall"]["mae"]] + [r["overall"]["mae"] for r in aug[key].get("perturbed", {}).values()])
            print(f"  trained {key} augmentation: clean MAE {aug[key]['overall']['mae']:.4f}, worst perturbed {worst:.4f}",
                  file=f)
    for a, r in ((s.get("backbones") or {}).get("rows") or {}).items():
        print(f"  backbone {a:<16} " + (f"test MSE {r['test_mse']:.4f}" if r.get("available") else "not available here"),
              file=f)
    if s.get("report"):
        print(f"  report: {s['report']}/report.md", file=f)


def _backbone_list(spec: str) -> list[str]:
    from i2j.models import canonical_arch

    if spec.strip() == "all":
        return list(BACKBONE_ORDER)
    out = []
    for s in spec.split(","):
        s = s.strip()
        if s:
            try:
                a = canonical_arch(s)
            except I2JError as e:
                raise EvaluationError(f"--backbones: {e}") from None
            if a not in out:
                out.append(a)
    return out

