"""Recipe variants of the backtest's research (docs/journal/backtest.md), run by
scripts/backtest_experiments.py; the library's backtest (:mod:`i2j.evaluate.backtest`: the
protocol, the nearest-neighbour recipes, the presets) does not use them.

- :func:`cnn_recipe`: a plain :func:`i2j.learn.train.train` before each origin, adapted by
  :func:`i2j.learn.adapt.adapt_checkpoint`;
- :func:`level_recipe` (:class:`LevelledReader`, :func:`side_offsets`): a recipe's reading
  corrected per side by the error on its newest held-out samples;
- :func:`mean_recipe` (:class:`MeanReader`): several recipes' readings averaged;
- :func:`dedrift_recipe`: a recipe trained on labels de-drifted to the rig's state at the origin;
- :func:`summary_table`: one row per recipe, every origin's MAE and 2σ coverage.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from i2j.evaluate.backtest import Recipe, feature_bank, fmt, ratios
from i2j.learn.knn_fit import adapt_knn, dedrift_labels, fit_knn
from i2j.learn.recipe import Relabelled
from i2j.sensor.knn import KnnFeatures


# ------------------------------------------------------------------------------------------
# The CNN recipes: i2j.train on the samples before the origin, i2j.adapt on the new frames.


def cnn_recipe(config, window: int = 0, val: int = 0, name: str = "cnn", workdir=None, adapt_config=None) -> Recipe:
    """:func:`i2j.learn.train.train` with ``config`` (a :class:`i2j.learn.train.TrainConfig`) on the newest
    ``window`` samples before the origin (0: all), the newest ``val`` of them held out to
    validate and calibrate σ (0: none; the config's forward block or the training residuals
    calibrate it). With ``workdir`` each origin's checkpoint is written there; adaptation is
    :func:`i2j.learn.adapt.adapt_checkpoint` with ``adapt_config`` (needs ``workdir``)."""
    from pathlib import Path

    trained: dict[tuple[int, int, int], Any] = {}  # one training per sample range, shared by wrappers

    def fit(ds, train_idx):
        from i2j.learn.train import train

        key = (train_idx[0], train_idx[-1], len(train_idx))
        if key in trained:
            return trained[key]
        idx = train_idx[-window:] if window else list(train_idx)
        tr, va = (idx[:-val], idx[-val:]) if val else (idx, None)
        out = None if workdir is None else Path(workdir) / f"{name.replace(' ', '_')}-{train_idx[-1] + 1}-{len(train_idx)}.pt"
        res = train(ds, tr, va, config, out=out, progress=False)
        res.sensor.checkpoint_path = out
        trained[key] = res.sensor
        return res.sensor

    def adapt(sensor, ds, adapt_idx, train_idx):
        from i2j.learn.adapt import adapt_checkpoint
        from i2j.sensor import JointSensor

        src = getattr(sensor, "checkpoint_path", None)
        if src is None:
            raise ValueError(f"recipe {name!r} adapts a written checkpoint: give it a workdir")
        out = Path(src).with_name(Path(src).stem + f"-adapted{len(adapt_idx)}.pt")
        adapt_checkpoint(str(src), ds, adapt_idx, out, adapt_config)
        return JointSensor.load(out)

    return Recipe(name, fit, adapt)


# ------------------------------------------------------------------------------------------
# Wrappers: a level correction from held-out newest samples; an average of readers.


class LevelledReader:
    """A reader whose value has a per-side offset subtracted (side by its own reading)."""

    def __init__(self, base, split: np.ndarray, offset: np.ndarray, sigma_scale: np.ndarray | None = None) -> None:
        self.base, self.split, self.offset = base, np.asarray(split), np.asarray(offset)
        self.sigma_scale = None if sigma_scale is None else np.asarray(sigma_scale)
        self.joints = getattr(base, "joints", None)

    def predict(self, images):
        v, s = self.base.predict(images)
        v = np.asarray(v, np.float64)
        side = (v >= self.split[None, :]).astype(int)
        v = v - np.take_along_axis(self.offset, side, 0)
        if s is not None and self.sigma_scale is not None:
            s = np.asarray(s, np.float64) * self.sigma_scale
        return v, s


def side_offsets(pred: np.ndarray, truth: np.ndarray, split: np.ndarray, shrink: float = 1.0) -> np.ndarray:
    """Per side (by the label) and joint ``[2, J]``: ``shrink`` × the mean error (pred − truth);
    0 where a side has fewer than 2 samples."""
    out = np.zeros((2, truth.shape[1]))
    for j in range(truth.shape[1]):
        for s, sel in enumerate((truth[:, j] < split[j], truth[:, j] >= split[j])):
            if sel.sum() >= 2:
                out[s, j] = shrink * (pred[sel, j] - truth[sel, j]).mean()
    return out


def level_recipe(base: Recipe, hold: int = 20, shrink: float = 1.0, name: str | None = None,
                 keep: dict | None = None) -> Recipe:
    """``base`` fitted without the newest ``hold`` samples; their mean error per side (the
    rig's level now against what the reader learnt) is subtracted from its readings. With
    ``keep`` (a dict) the base reader of each origin is kept there, keyed by the origin."""

    def fit(ds, train_idx):
        inner = base.fit(ds, list(train_idx[:-hold]))
        held = list(train_idx[-hold:])
        v, _ = inner.predict([ds.image(i) for i in held])
        y = np.asarray(ds.labels(), np.float64)[held]
        split = np.median(np.asarray(ds.labels(), np.float64)[train_idx], axis=0)
        if keep is not None:
            keep[train_idx[-1] + 1] = inner
        return LevelledReader(inner, split, side_offsets(np.asarray(v, np.float64), y, split, shrink))

    return Recipe(name or f"{base.name}, level of newest {hold}", fit)


class MeanReader:
    """The weighted mean of several readers' values; σ² the weighted mean of their σ² plus
    the spread of their values."""

    def __init__(self, readers: Sequence, weights: Sequence[float]) -> None:
        self.readers, self.weights = list(readers), np.asarray(weights, np.float64) / np.sum(weights)

    def predict(self, images):
        out = [r.predict(images) for r in self.readers]
        v = np.stack([np.asarray(o[0], np.float64) for o in out])
        s = np.stack([np.asarray(o[1], np.float64) for o in out])
        w = self.weights[:, None, None]
        mean = (w * v).sum(0)
        return mean, np.sqrt((w * s ** 2).sum(0) + (w * (v - mean) ** 2).sum(0))


def mean_recipe(recipes: Sequence[Recipe], weights: Sequence[float] | None = None, name: str | None = None) -> Recipe:
    """Every recipe fitted on the same samples; their readings averaged (:class:`MeanReader`)."""
    w = list(weights) if weights is not None else [1.0] * len(recipes)

    def fit(ds, train_idx):
        return MeanReader([r.fit(ds, train_idx) for r in recipes], w)

    return Recipe(name or " + ".join(r.name for r in recipes), fit)


# ------------------------------------------------------------------------------------------
# Training on de-drifted labels: the bank's labels moved to the rig's state now (i2j.learn.knn_fit).


def dedrift_recipe(base: Recipe, window: int = 300, dedrift: int = 5, k: int = 3, spec: KnnFeatures = KnnFeatures(),
                   iters: int = 1, name: str | None = None) -> Recipe:
    """``base`` fitted on the newest ``window`` samples before the origin with their labels
    de-drifted to the rig's state at the origin (:func:`i2j.learn.knn_fit.dedrift_labels`, nearest
    neighbours in ``spec``'s features). Its adaptation fits ``base`` afresh on those samples
    and the new frames, the old labels moved to the new frames' state (:func:`i2j.learn.knn_fit.adapt_knn`)."""
    cache: dict[int, np.ndarray] = {}

    def window_of(train_idx):
        return list(train_idx[-window:]) if window else list(train_idx)

    def fit(ds, train_idx):
        idx = window_of(train_idx)
        y = np.asarray(ds.labels(), np.float64)[idx]
        moved = dedrift_labels(feature_bank(ds, idx, spec, cache), y, k, "uniform", dedrift, np.median(y, 0), iters)
        return base.fit(Relabelled(ds, idx, moved), idx)

    def adapt(reader, ds, adapt_idx, train_idx):
        idx = window_of(train_idx)
        y = np.asarray(ds.labels(), np.float64)
        knn = fit_knn(feature_bank(ds, idx, spec, cache), y[idx], spec, k, calib=0, dedrift=dedrift, iters=iters)
        knn = adapt_knn(knn, feature_bank(ds, adapt_idx, spec, cache), y[adapt_idx])
        both = idx + list(adapt_idx)
        return base.fit(Relabelled(ds, both, knn.labels), both)

    return Recipe(name or f"{base.name} on labels de-drifted over {dedrift}", fit, adapt)


def summary_table(results: Sequence[dict], baseline: dict, joint: str = "b") -> str:
    """A markdown table, one row per recipe: MAE at each origin (its ratio to the baseline),
    the mean MAE, the worst ratio, 2σ coverage at each origin and its mean, seconds to fit."""
    origins = [p["origin"] for p in baseline["origins"]]
    head = " | ".join(f"MAE {o}" for o in origins)
    cov = " | ".join(f"2σ {o}" for o in origins)
    lines = [f"| recipe ({joint}) | {head} | mean MAE | worst ratio | {cov} | mean 2σ | fit s |",
             "|---" * (2 * len(origins) + 5) + "|"]
    for res in results:
        r = ratios(res, baseline, joint)
        maes = " | ".join(f"{fmt(p['joints'][joint]['mae'])} ({fmt(q)})" for p, q in zip(res["origins"], r))
        covs = " | ".join(fmt(p["joints"][joint]["cover_2s"], True) for p in res["origins"])
        secs = max(p["fit_s"] + (p["adapt_s"] or 0) for p in res["origins"])
        lines.append(f"| {res['recipe']} | {maes} | {fmt(res['mean'][joint]['mae'])} | {fmt(max(r))} | {covs} | "
                     f"{fmt(res['mean'][joint]['cover_2s'], True)} | {secs:.1f} |")
    return "\n".join(lines)
