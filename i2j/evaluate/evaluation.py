"""Evaluation of a joint sensor: the paper's whole evaluation, on any data set.

- :func:`evaluate`: a sensor on samples of a data set, clean and under the paper's
  perturbations (:mod:`i2j.perturb`), with the paper's metrics per joint (:mod:`i2j.evaluate.metrics`).
- :func:`kfold`: k-fold cross-validation without shuffling (the paper: 10), one model trained
  per fold through :func:`i2j.learn.train.train`.
- :func:`print_summary`: the readable face of a summary.

The paper's other experiments (robustness with augmentation, backbones) are in
:mod:`i2j.evaluate.paper`; the report in :mod:`i2j.evaluate.report`. Angles in rad, times in s.
Perturbed images are drawn as :func:`i2j.learn.data.predict_conditions` says, so a figure does
not depend on the batch size or on which other perturbations ran.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from i2j.errors import EvaluationError
from i2j.evaluate.metrics import kfold_indices, overall, per_joint
from i2j.learn.data import CLEAN, predict_conditions, truth_of
from i2j.perturb import parse_names
from i2j.sensor import JointSensor

# i2j.learn.train and i2j.sensor.checkpoint (torch) are imported where a model is trained or a .pt
# read: `i2j evaluate` of a model with a cached exported form runs without torch

# ------------------------------------------------------------------------------------------
# Scores.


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
# Experiments that train models (through NET's i2j.learn.train).


def base_config(sensor=None, arch: str | None = None, epochs: int | None = None, seed: int | None = None,
                preset: str | None = None):
    """The training recipe to repeat: the sensor's own (from its checkpoint) when known, with
    ``epochs`` / ``seed`` / ``arch`` overridden; otherwise ``preset`` (default ``default``)."""
    from i2j.learn.train import TrainConfig

    stored = None
    ck = checkpoint_dict(sensor) if sensor is not None else None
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


def train_once(ds, train_idx, val_idx, config, out: Path | None, progress: bool):
    """One model of ``config`` trained on ``train_idx``, validated on ``val_idx`` (a ``TrainResult``)."""
    from i2j.learn.train import train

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
        res = train_once(ds, train_idx, val, config, None if out_dir is None else out_dir / f"fold{i:02d}.pt", progress)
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


# ------------------------------------------------------------------------------------------
# Sensor and checkpoint access.


def load_sensor(model: str):
    """A :class:`i2j.sensor.JointSensor` from a checkpoint path or a shipped model name."""
    return JointSensor.load(model)


def checkpoint_dict(sensor) -> dict | None:
    for attr in ("checkpoint", "ckpt", "meta"):
        d = getattr(sensor, attr, None)
        if isinstance(d, dict) and ("history" in d or "config" in d):
            return d
    path = getattr(sensor, "path", None) or getattr(sensor, "checkpoint_path", None)
    if path:
        try:
            from i2j.sensor.checkpoint import read_checkpoint

            return read_checkpoint(path)
        except Exception:
            return None
    return None


def history_of(sensor) -> list[dict]:
    """Per-epoch training history carried by the sensor's checkpoint ([] when unknown)."""
    h = getattr(sensor, "history", None)
    if isinstance(h, list):
        return h
    d = checkpoint_dict(sensor)
    return list(d.get("history") or []) if d else []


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
