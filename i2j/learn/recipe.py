"""A preset's data side around a training: which samples train, their labels, and σ on forward errors.

A preset (:mod:`i2j.learn.presets`) may carry :data:`i2j.learn.presets.DATA_KEYS`: ``window`` (train
on the newest N samples given), ``dedrift`` (their labels moved to the rig's state at the newest,
:func:`i2j.learn.knn_fit.dedrift_labels` in the nearest-neighbour features), and ``sigma_calib`` /
``sigma_history`` (σ's scale fitted so that 2σ holds ``sigma_cover``, default 95 %, of the errors the same recipe makes on
the next ``sigma_calib`` samples after each of ``sigma_history`` pseudo-origins inside the data —
what the next block will suffer, drift included; the model's own validation or training
residuals ignore the drift), and ``pretrain`` (first train on every sample given in the window's
label range, the older ones too, then train the window from those weights). The research behind it: docs/journal/backtest.md. Arch ``knn``
presets are fitted by :func:`i2j.learn.knn_fit.train_knn`; :func:`train_preset` dispatches.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from i2j.errors import TrainError
from i2j.learn.knn_fit import dedrift_labels, train_knn
from i2j.learn.sigma_fit import cover_scale
from i2j.learn.train import TrainConfig, TrainResult, train
from i2j.sensor.checkpoint import read_checkpoint, save_checkpoint
from i2j.sensor.knn import KNN_ARCH, KnnFeatures, features

#: The share of forward errors 2σ is fitted to hold, unless a preset says (``sigma_cover``).
SIGMA_COVER = 0.95


class Relabelled:
    """A data set whose labels of some samples are replaced (the images are the same)."""

    def __init__(self, ds, indices: Sequence[int], labels: np.ndarray) -> None:
        self.ds, self.joints, self.root = ds, list(ds.joints), getattr(ds, "root", None)
        self.meta = getattr(ds, "meta", {})
        self._labels = np.asarray(ds.labels(), np.float64).copy()
        self._labels[list(indices)] = labels

    def __len__(self) -> int:
        return len(self.ds)

    def labels(self, true: bool = False) -> np.ndarray:
        return self.ds.labels(true) if true else self._labels.copy()

    def image(self, i: int) -> np.ndarray:
        return self.ds.image(i)


@dataclass
class WindowFit:
    """How a recipe's samples are chosen and labelled (:data:`i2j.learn.presets.DATA_KEYS`)."""

    window: int = 0
    dedrift: int = 0
    sigma_calib: int = 0
    sigma_history: int = 0
    sigma_cover: float = SIGMA_COVER
    pretrain: int = 0

    def samples(self, train_idx: Sequence[int]) -> list[int]:
        return list(train_idx[-self.window:]) if self.window else list(train_idx)


def dedrifted(ds, idx: Sequence[int], m: int, cache: dict | None = None):
    """``ds`` with the labels of ``idx`` de-drifted over ``m`` samples a side (3-NN in the baseline's
    features); ``cache`` keeps features by sample index across calls."""
    cache = {} if cache is None else cache
    missing = [i for i in idx if i not in cache]
    for i, f in zip(missing, features([ds.image(i) for i in missing], KnnFeatures())):
        cache[i] = f
    y = np.asarray(ds.labels(), np.float64)[list(idx)]
    moved = dedrift_labels(np.stack([cache[i] for i in idx]), y, 3, "uniform", m, np.median(y, 0))
    return Relabelled(ds, idx, moved)


def fit_window(ds, train_idx: Sequence[int], config: TrainConfig, how: WindowFit, out, progress: bool = False,
               cache: dict | None = None) -> TrainResult:
    """One training of ``config`` on ``how``'s window of ``train_idx`` (labels de-drifted), σ
    as :func:`i2j.learn.train.train` fits it (training residuals: no validation set). With
    ``how.pretrain``: first :func:`pretrain` on the samples of ``train_idx`` in the window's label
    range (:func:`pretrain_samples`); the window's
    training starts from those weights, all its epochs at ``config.lr_finetune``."""
    idx = how.samples(train_idx)
    if not how.pretrain:
        data = dedrifted(ds, idx, how.dedrift, cache) if how.dedrift else ds
        return train(data, idx, None, config, out=out, progress=progress)
    with tempfile.TemporaryDirectory() as tmp:
        pre = pretrain(ds, train_idx, config, how, Path(tmp) / "pretrained.pt", cache, progress)
        warm = replace(config, init=str(pre), transfer_fraction=0.0)
        return fit_window(ds, train_idx, warm, replace(how, pretrain=0), out, progress, cache)


def pretrain_samples(ds, train_idx: Sequence[int], how: WindowFit) -> list[int]:
    """The samples of ``train_idx`` a pre-training uses: those whose every label lies within the
    range of the window's labels (the rig's operating range now; an older set-up with a joint held
    elsewhere, e.g. the real photographs 1–399 with joint a at 9.5–10.7 rad, is left out)."""
    y = np.asarray(ds.labels(), np.float64)
    win = y[how.samples(train_idx)]
    idx = np.asarray(train_idx, int)
    inside = ((y[idx] >= win.min(0) - 1e-6) & (y[idx] <= win.max(0) + 1e-6)).all(1)
    return [int(i) for i in idx[inside]]


def pretrain(ds, train_idx: Sequence[int], config: TrainConfig, how: WindowFit, out: Path,
             cache: dict | None = None, progress: bool = False) -> Path:
    """``config`` trained for ``how.pretrain`` epochs on :func:`pretrain_samples` of ``train_idx``
    (the older ones teach the look of the arm; labels de-drifted over ``how.dedrift`` a side, so
    each is moved to the rig's state at the newest) → the checkpoint ``out``."""
    idx = pretrain_samples(ds, train_idx, how)
    data = dedrifted(ds, idx, how.dedrift, cache) if how.dedrift else ds
    train(data, idx, None, replace(config, epochs=int(how.pretrain)), out=out, progress=progress)
    return out


#: Shares at which the forward errors' |error| / σ is recorded in the calibration (``forward_z``).
Z_SHARES = (0.5, 0.8, 0.9, 0.95, 0.97, 0.98, 0.99, 1.0)


def _plain(sensor):
    """The same sensor on the torch engine's plain module (a training's own sensor is one: no
    trace, which would read ~1e-7 rad apart and make σ's fit differ run to run)."""
    from i2j.sensor import JointSensor

    return sensor if sensor.engine == "torch" else JointSensor(sensor.torch_model(), sensor.checkpoint, sensor.path)


def forward_factor(ds, train_idx: Sequence[int], config: TrainConfig, how: WindowFit, cache: dict | None = None,
                   progress: bool = False) -> tuple[np.ndarray, dict, np.ndarray]:
    """Per joint, the factor on the served σ that makes 2σ hold ``how.sigma_cover`` of the
    forward errors: at pseudo-origins ``n − sigma_calib·i`` (i = 1 … ``sigma_history``) the recipe
    is fitted on the samples before and reads the next ``sigma_calib``. Returns ``(factor [J],
    {"n", "mae" [J], "cover_1s" [J], "cover_2s" [J]} of the forward errors with σ so scaled,
    |error| / σ at :data:`Z_SHARES` [S, J])``."""
    n, z, err = len(train_idx), [], []
    for i in range(1, how.sigma_history + 1):
        p = n - how.sigma_calib * i
        if len(how.samples(train_idx[:p])) < 2 * how.sigma_calib:
            break
        res = fit_window(ds, train_idx[:p], config, how, None, progress, cache)
        nxt = list(train_idx[p:p + how.sigma_calib])
        v, s = _plain(res.sensor).predict([ds.image(j) for j in nxt])
        err.append(np.abs(v - np.asarray(ds.labels(), np.float64)[nxt]))
        z.append(err[-1] / np.maximum(s, 1e-9))
    if not z:
        return np.ones(len(ds.joints)), {"n": 0}, np.full((len(Z_SHARES), len(ds.joints)), np.nan)
    z, err = np.concatenate(z), np.concatenate(err)
    factor = cover_scale(z, how.sigma_cover, axis=0)
    stats = {"n": len(z), "mae": err.mean(0), "cover_1s": (z <= factor).mean(0), "cover_2s": (z <= 2 * factor).mean(0)}
    return factor, stats, np.quantile(z, Z_SHARES, axis=0)


def _refuse_unused(config: TrainConfig, how: WindowFit, val_idx: Sequence[int] | None, resume: bool) -> None:
    """A :class:`TrainError` naming ``--val-range`` or ``--resume`` where the recipe would ignore it:
    a nearest-neighbour reader, and a preset with data keys, fit σ inside the training samples (no
    validation set) and resume nothing."""
    if config.arch == KNN_ARCH:
        what, fits = "the nearest-neighbour reader (arch knn)", "is fitted in one step, with no training to resume"
    elif how.window or how.dedrift or how.sigma_history or how.pretrain:
        what, fits = f"preset {config.preset!r}", "runs its trainings afresh (its window's, one per pseudo-origin of σ, and their pre-trainings)"
    else:
        return
    if val_idx:
        raise TrainError(f"--val-range: {what} fits σ inside --train-range and takes no validation set: leave "
                         "--val-range out (and give those samples to --train-range if it should use them)")
    if resume:
        raise TrainError(f"--resume: {what} {fits}: leave --resume out")


def _refuse_pretrain(config: TrainConfig, how: WindowFit) -> None:
    """A :class:`TrainError` where ``pretrain`` cannot be honoured: a nearest-neighbour reader (no
    network), no window of at least 2 to take the label range from (the pre-training would be the
    window's own training twice), or ``--forward-block`` (its extra trainings start from no
    pre-training)."""
    if not how.pretrain:
        return
    if how.pretrain < 0:
        raise TrainError(f"pretrain {how.pretrain}: give a count of epochs ≥ 0 (0: no pre-training)")
    if config.arch == KNN_ARCH:
        raise TrainError("pretrain: the nearest-neighbour reader (arch knn) has no network to pre-train")
    if how.window < 2:
        raise TrainError(f"pretrain needs a window of the newest N ≥ 2 samples to take its label range from "
                         f"(window {how.window}): give the preset a window")
    if config.forward_block:
        raise TrainError(f"--forward-block {config.forward_block} with pretrain: the drift extrapolation's "
                         "trainings would not start from the pre-training; leave --forward-block out")


def train_preset(ds, train_idx: Sequence[int], val_idx: Sequence[int] | None, config: TrainConfig, how: WindowFit,
                 out: str | os.PathLike | None, progress: bool = True, resume: bool = False) -> TrainResult:
    """The whole recipe: a nearest-neighbour reader (``config.arch == "knn"``), a plain
    :func:`i2j.learn.train.train` (no data keys), or the window, de-drifted labels and σ on
    forward errors. The checkpoint records the data keys under ``provenance.recipe``. ``val_idx``
    and ``resume`` are for a plain training: the other two refuse them (:class:`TrainError`)."""
    import time

    from i2j.sensor import JointSensor

    t0 = time.time()
    if config.arch == KNN_ARCH and config.init:
        raise TrainError(f"--init {config.init}: the nearest-neighbour reader (arch knn) has no network weights to start from")
    _refuse_unused(config, how, val_idx, resume)
    _refuse_pretrain(config, how)
    if config.arch == KNN_ARCH:
        d, _ = train_knn(ds, train_idx, config.model_options, out, progress)
        return TrainResult(Path(out) if out else None, JointSensor.from_checkpoint(d), [], d["calibration"],
                           time.time() - t0)
    if not (how.window or how.dedrift or how.sigma_history or how.pretrain):
        return train(ds, train_idx, val_idx, config, out=out, progress=progress, resume=resume)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(out) if out else Path(tmp) / "model.pt"
        cache: dict = {}
        res = fit_window(ds, train_idx, config, how, path, progress, cache)
        d = read_checkpoint(path)
        if how.sigma_history and how.sigma_calib:
            factor, stats, zq = forward_factor(ds, train_idx, config, how, cache, progress=False)
            n = stats["n"]
            for j, name in enumerate(ds.joints):
                c = d["calibration"][name]
                # mae and coverage of the forward errors (what σ now holds); the training residuals' kept apart
                c.update({f"train_{k}": c.pop(k) for k in ("mae", "cover_1s", "cover_2s") if k in c})
                if n:
                    c.update({k: float(stats[k][j]) for k in ("mae", "cover_1s", "cover_2s")}, n=int(n))
                c.update(sigma_scale=float(c["sigma_scale"] * factor[j]), forward_factor=float(factor[j]),
                         forward_z={str(q): float(x) for q, x in zip(Z_SHARES, zq[:, j])},
                         on=f"forward errors at {how.sigma_history} pseudo-origins {how.sigma_calib} apart ({n} errors, "
                            f"2σ holding {100 * how.sigma_cover:.0f} %)")
        d["provenance"]["recipe"] = {"window": how.window, "dedrift": how.dedrift, "sigma_calib": how.sigma_calib,
                                     "sigma_history": how.sigma_history, "sigma_cover": how.sigma_cover,
                                     "pretrain": how.pretrain}
        if how.pretrain:  # the pre-training's file was temporary: say what it was, not where
            d["config"].update(init=config.init, transfer_fraction=config.transfer_fraction)
            d["provenance"]["init"] = d["provenance"].get("init", {}) | {
                "checkpoint": f"pre-trained by the recipe ({how.pretrain} epochs on the samples in the window's "
                              "label range; the window's epochs then all at lr_finetune)",
                "from": Path(config.init).name if config.init else None}
        if out:
            save_checkpoint(path, d)
        return TrainResult(Path(out) if out else None, JointSensor.from_checkpoint(d), res.history,
                           d["calibration"], time.time() - t0)
