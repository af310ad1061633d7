"""The nearest-neighbour reader's fits: σ on forward errors, de-drifted labels, adaptation, the checkpoint.

The reader itself (features, the neighbour lookup, σ from the spread) is applied by
:mod:`i2j.sensor.knn`; here it is fitted. The research behind each fit is in
docs/journal/backtest.md. Features ``[N, D]`` float32 in time order (oldest first), labels rad
``[N, J]``.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from i2j.learn.sigma_fit import cover_scale
from i2j.sensor.knn import KnnFeatures, KnnReader, knn_values, neighbours


def fit_sigma(err: np.ndarray, spread: np.ndarray, target: float = 0.95) -> tuple[float, float]:
    """``(scale, floor)`` so that 2·σ, σ = scale·√(spread² + floor²), holds ``target`` of |err|.

    ``err``, ``spread``: ``[N]`` rad of one joint. The floor is the median |err| (a neighbour set
    that agrees can still be wrong); the scale is the smallest that holds the target share.
    """
    a = np.abs(np.asarray(err, np.float64))
    floor = max(float(np.median(a)), 1e-3)
    base = np.sqrt(np.asarray(spread, np.float64) ** 2 + floor ** 2)
    return cover_scale(a / base, target), floor


def level_offsets(bank: np.ndarray, labels: np.ndarray, k: int, weighting: str, newest: int,
                  split: np.ndarray) -> np.ndarray:
    """Per side and joint ``[2, J]``: the mean leave-one-out residual (reading − label) of the
    bank's ``newest`` samples on that side of ``split`` (by their label); 0 where a side has
    fewer than 2. Where the rig drifted, the newest samples read off by how far it went."""
    out = np.zeros((2, labels.shape[1]))
    if newest <= 0 or len(bank) <= k + 2:
        return out
    idx, dist = neighbours(bank, bank, k, exclude_self=True)
    v, _ = knn_values(labels, idx, dist, weighting)
    res = v - labels
    for j in range(labels.shape[1]):
        for s, sel in enumerate((labels[:, j] < split[j], labels[:, j] >= split[j])):
            pick = np.flatnonzero(sel)[-newest:]
            if len(pick) >= 2:
                out[s, j] = res[pick, j].mean()
    return out


def running_mean(z: np.ndarray, m: int) -> np.ndarray:
    """The mean of each element's ``m`` nearest in order (a centred window, shifted inward at
    the ends), shape of ``z``."""
    c = np.concatenate([[0.0], np.cumsum(z)])
    n = len(z)
    lo = np.clip(np.arange(n) - m // 2, 0, max(n - m, 0))
    hi = np.minimum(lo + m, n)
    return (c[hi] - c[lo]) / (hi - lo)


def dedrift_labels(bank: np.ndarray, labels: np.ndarray, k: int, weighting: str, m: int, split: np.ndarray,
                   iters: int = 1) -> np.ndarray:
    """The bank's labels moved to where the rig is now, rad ``[N, J]``.

    The map image → label moves over time by an offset c(t) per side of each joint (each
    tendon drifts on its own; DESIGN.md). A sample's leave-one-out residual (reading − label)
    is about the mean c of its neighbours minus its own c, so −residual, averaged over the
    ``m`` samples of its side nearest in time, traces c(t) up to a constant; each label is
    moved by the difference between that trace at the newest samples and at its own time.
    ``iters`` repeats it on the moved labels (0 or ``m`` 0: labels unchanged).
    """
    y = np.asarray(labels, np.float64).copy()
    if m <= 0 or iters <= 0 or len(bank) <= k + 2:
        return y
    idx, dist = neighbours(bank, bank, k, exclude_self=True)
    side_of = [(labels[:, j] < split[j], labels[:, j] >= split[j]) for j in range(labels.shape[1])]
    for _ in range(iters):
        v, _ = knn_values(y, idx, dist, weighting)
        res = v - y
        for j in range(labels.shape[1]):
            for sel in side_of[j]:
                if sel.sum() < 2:
                    continue
                trace = running_mean(-res[sel, j], min(m, int(sel.sum())))
                now = float(np.mean(-res[sel, j][-min(m, int(sel.sum())):]))
                y[sel, j] -= trace - now
    return y


def _core(feats, labels, spec, k, weighting, level, shrink, dedrift=0, iters=1, trim=0.0) -> KnnReader:
    split = np.median(labels, axis=0)
    labels = dedrift_labels(feats, labels, k, weighting, dedrift, split, iters)
    off = shrink * level_offsets(feats, labels, k, weighting, level, split)
    j = labels.shape[1]
    return KnnReader(spec, k, weighting, feats, labels, split, off, np.ones(j), np.zeros(j), trim)


def forward_residuals(feats: np.ndarray, labels: np.ndarray, spec: KnnFeatures, k: int, weighting: str,
                      level: int, shrink: float, window: int, horizon: int, origins: int,
                      dedrift: int = 0, iters: int = 1, trim: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Errors and spreads ``[M, J]`` of the reader on the samples after pseudo-origins inside the
    data: at ``n − horizon·i`` for i = 1 … ``origins``, a reader fitted on the ``window`` samples
    before reads the next ``horizon``: what the next block will suffer, drift included."""
    n = len(feats)
    errs, spreads = [], []
    for i in range(1, max(origins, 1) + 1):
        p = n - horizon * i
        lo = max(0, p - window)
        if p - lo <= k + level + 1:
            break
        early = _core(feats[lo:p], labels[lo:p], spec, k, weighting, level, shrink, dedrift, iters, trim)
        v, spread = early.read_raw(feats[p:p + horizon])
        errs.append(v - labels[p:p + horizon])
        spreads.append(spread)
    if not errs:
        return np.zeros((0, labels.shape[1])), np.zeros((0, labels.shape[1]))
    return np.concatenate(errs), np.concatenate(spreads)


def fit_knn(feats: np.ndarray, labels: np.ndarray, spec: KnnFeatures = KnnFeatures(), k: int = 3,
            weighting: str = "uniform", calib: int = 20, target: float = 0.95, level: int = 0,
            shrink: float = 1.0, window: int = 0, history: int = 1, dedrift: int = 0, iters: int = 1,
            trim: float = 0.0) -> KnnReader:
    """A reader over the newest ``window`` (0: all) of ``feats`` ``[N, D]`` (time order, oldest
    first) with labels rad ``[N, J]``.

    ``level``: the newest samples whose residual corrects each side's reading
    (:func:`level_offsets`: that many per side, times ``shrink``; 0: off). ``dedrift``: the
    bank's labels are first moved to the rig's state now (:func:`dedrift_labels` over ``dedrift``
    samples a side, ``iters`` times; 0: off). σ is calibrated on forward splits
    (:func:`forward_residuals`): at ``history`` pseudo-origins ``calib`` apart, the same reader
    fitted on the ``window`` samples before reads the next ``calib`` (give ``window + calib ·
    history`` samples for full-size early banks). With ``calib`` 0, or too few samples, σ comes
    from leave-one-out residuals over the bank, which ignore drift and are optimistic about the
    next block.
    """
    feats = np.asarray(feats, np.float32)
    labels = np.asarray(labels, np.float64).reshape(len(feats), -1)
    n = len(feats)
    w = min(window or n, n)
    err = np.zeros((0, labels.shape[1]))
    if calib:
        err, spread = forward_residuals(feats, labels, spec, k, weighting, level, shrink, w, calib, history,
                                        dedrift, iters, trim)
    if not len(err):
        idx, dist = neighbours(feats[n - w:], feats[n - w:], k, exclude_self=True)
        v, spread = knn_values(labels[n - w:], idx, dist, weighting)
        err = v - labels[n - w:]
    fits = [fit_sigma(err[:, j], spread[:, j], target) for j in range(labels.shape[1])]
    reader = _core(feats[n - w:], labels[n - w:], spec, k, weighting, level, shrink, dedrift, iters, trim)
    return replace(reader, scale=np.array([f[0] for f in fits]), floor=np.array([f[1] for f in fits]))


def side_masks(values: np.ndarray, split: float) -> tuple[np.ndarray, np.ndarray]:
    """The two sides of a joint's ``split``: ``values < split`` and ``values >= split``."""
    return values < split, values >= split


def adapt_knn(reader: KnnReader, feats: np.ndarray, labels: np.ndarray, target: float = 0.95) -> KnnReader:
    """``reader`` moved to the rig's state of a few new labelled frames (``feats`` ``[M, D]``,
    ``labels`` rad ``[M, J]``), which join its bank.

    The new frames, read by the old bank, are off by an offset per side of each joint (the rig
    jumped or drifted; each tendon on its own); the bank's labels on that side are moved by it.
    σ's scale is fitted on the new frames, each read with the offset fitted on the others
    (leave-one-out), so that 2σ holds ``target`` of them; σ never narrows below the old.
    """
    feats = np.asarray(feats, np.float32)
    labels = np.asarray(labels, np.float64).reshape(len(feats), -1)
    v, spread = reader.read_raw(feats)
    v = v + np.take_along_axis(reader.offset, (v >= reader.split[None, :]).astype(int), 0)  # the raw reading
    res = v - labels
    moved = reader.labels.copy()
    err = np.zeros_like(res)
    for j in range(labels.shape[1]):
        for new_side, bank_side in zip(side_masks(labels[:, j], reader.split[j]),
                                       side_masks(reader.labels[:, j], reader.split[j])):
            n = int(new_side.sum())
            if n == 0:
                continue
            moved[bank_side, j] -= res[new_side, j].mean()
            loo = (res[new_side, j].sum() - res[new_side, j]) / max(n - 1, 1) if n > 1 else np.zeros(1)
            err[new_side, j] = res[new_side, j] - loo
    fits = [fit_sigma(err[:, j], spread[:, j], target) for j in range(labels.shape[1])]
    scale = np.maximum([f[0] for f in fits], reader.scale)
    floor = np.maximum([f[1] for f in fits], reader.floor)
    return replace(reader, bank=np.concatenate([reader.bank, feats]), labels=np.concatenate([moved, labels]),
                   offset=np.zeros_like(reader.offset), scale=scale, floor=floor)


# ------------------------------------------------------------------------------------------
# The reader as a sensor: a checkpoint of arch "knn" (i2j.sensor.JointSensor serves it).

#: The options of a nearest-neighbour recipe (``model_options`` of an ``arch = "knn"`` preset) and
#: their defaults: issue 16's baseline.
#: ``adapt``: how a backtest adapts it to new frames — ``bank`` (the new frames replace the oldest)
#: or ``shift`` (:func:`adapt_knn`: the bank's labels moved to the new frames' state, the frames added).
KNN_OPTIONS = dict(window=100, k=3, dedrift=0, calib=20, history=1, weighting="uniform", level=0,
                   features=KnnFeatures().to_dict(), adapt="bank", trim=0.0)


def knn_options(options: dict | None) -> dict:
    """``options`` on top of :data:`KNN_OPTIONS`; refuses unknown keys."""
    from i2j.errors import TrainError

    out = dict(KNN_OPTIONS, **(options or {}))
    bad = [k for k in out if k not in KNN_OPTIONS]
    if bad:
        raise TrainError(f"unknown nearest-neighbour options {bad}: use {', '.join(KNN_OPTIONS)}")
    return out


def fit_knn_options(feats: np.ndarray, labels: np.ndarray, options: dict) -> KnnReader:
    """:func:`fit_knn` on the newest ``window + calib·history`` samples, with ``options``
    (:func:`knn_options`)."""
    o = knn_options(options)
    n = o["window"] + o["calib"] * o["history"] if o["window"] else len(feats)
    return fit_knn(feats[-n:], labels[-n:], KnnFeatures.from_dict(o["features"]), o["k"], o["weighting"], o["calib"],
                   level=o["level"], window=o["window"], history=o["history"], dedrift=o["dedrift"], trim=o["trim"])


def knn_checkpoint(reader: KnnReader, joints: list[str], options: dict, provenance: dict | None = None) -> dict:
    """The checkpoint dict of a fitted reader (arrays as tensors; σ's scale per joint in
    ``calibration``, as a network's)."""
    import torch

    from i2j.sensor.knn import KNN_ARCH
    from i2j.sensor.readout import SIGMA_FLOOR_RAD

    spec = reader.spec
    knn = reader.to_dict()
    knn["bank"] = torch.from_numpy(np.ascontiguousarray(knn["bank"]))
    knn["labels"] = torch.from_numpy(np.ascontiguousarray(knn["labels"]))
    pre = {"width": spec.size[0], "height": spec.size[1], "interpolation": "area", "crop": list(spec.crop),
           "color": "bgr", "mean": None, "std": None}
    o = knn_options(options)
    on = (f"forward errors at {o['history']} pseudo-origins {o['calib']} apart" if o["calib"]
          else "leave-one-out residuals (optimistic)")
    cal = {j: {"sigma_scale": float(reader.scale[i]), "sigma_floor": SIGMA_FLOOR_RAD, "on": on,
               "knn_floor": float(reader.floor[i])} for i, j in enumerate(joints)}
    return {"arch": KNN_ARCH, "model_options": {}, "state_dict": {}, "preprocess": pre, "joints": list(joints),
            "knn": knn, "calibration": cal, "config": {"arch": KNN_ARCH, "knn": o}, "history": [],
            "provenance": dict(provenance or {})}


def train_knn(ds, train_idx, options: dict | None, out=None, progress: bool = False) -> tuple[dict, KnnReader]:
    """Fit a reader on samples ``train_idx`` of ``ds`` (time order) and, with ``out``, write its
    checkpoint. Returns ``(checkpoint dict, reader)``."""
    from i2j.errors import TrainError
    from i2j.sensor.checkpoint import save_checkpoint
    from i2j.sensor.knn import features

    o = knn_options(options)
    idx = list(train_idx)
    n = o["window"] + o["calib"] * o["history"] if o["window"] else len(idx)
    idx = idx[-n:]
    if len(idx) < o["k"] + 2:
        raise TrainError(f"a {o['k']}-NN reader needs at least {o['k'] + 2} training samples, got {len(idx)}")
    spec = KnnFeatures.from_dict(o["features"])
    images = ds.images(idx) if hasattr(ds, "images") else (ds.image(i) for i in idx)
    if progress:
        import sys

        from tqdm import tqdm

        images = tqdm(images, total=len(idx), desc="features", unit="img", file=sys.stderr, leave=False)
    feats = features(list(images), spec)
    labels = np.asarray(ds.labels(), np.float64)[idx]
    reader = fit_knn_options(feats, labels, o)
    prov = {"dataset_name": str(getattr(ds, "root", "") or "").rstrip("/").split("/")[-1],
            "train_range": [int(idx[0]), int(idx[-1]) + 1], "bank": [int(idx[-len(reader.bank)]), int(idx[-1]) + 1]}
    d = knn_checkpoint(reader, list(ds.joints), o, prov)
    if out is not None:
        save_checkpoint(out, d)
    return d, reader
