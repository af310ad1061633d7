"""The nearest-neighbour reader: a joint value from the labelled photographs that look most alike.

The simplest reader of the real photographs, and the baseline every recipe is judged against
(docs/journal/backtest.md): each image becomes a short vector (grey, cropped, area-resized,
zero mean, unit norm), and a query reads the mean label of its ``k`` nearest vectors (Euclidean).
Its σ comes from the neighbours' spread, scaled by a factor fitted so that 2σ holds the errors of
a forward split (the newest samples of the window read from the older ones: what the next block
will see, drift included).

Pure numpy and OpenCV; images are BGR uint8 ``[H, W, 3]`` (or grey ``[H, W]``), labels rad
``[N, J]``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import cv2
import numpy as np

#: The baseline's look: crop x 0.25–1, y 0–0.8 of the frame, 32×24 area resize, grey.
BASELINE_CROP = (0.25, 0.0, 1.0, 0.8)
BASELINE_SIZE = (32, 24)
KINDS = ("pixel", "grad", "pixel+grad")


@dataclass(frozen=True)
class KnnFeatures:
    """How an image becomes a vector.

    Attributes:
        crop: ``(x0, y0, x1, y1)`` fractions of the frame's width and height.
        size: ``(width, height)`` of the area resize, pixels.
        kind: ``pixel`` (grey values), ``grad`` (Sobel x and y of the resized grey image) or
            ``pixel+grad`` (both, each unit norm, concatenated).
        blur: Gaussian σ in pixels of the resized image before the features (0: none).
    """

    crop: tuple[float, float, float, float] = BASELINE_CROP
    size: tuple[int, int] = BASELINE_SIZE
    kind: str = "pixel"
    blur: float = 0.0

    def __post_init__(self) -> None:
        x0, y0, x1, y1 = self.crop
        if not (0 <= x0 < x1 <= 1 and 0 <= y0 < y1 <= 1):
            raise ValueError(f"crop {self.crop}: need 0 <= x0 < x1 <= 1 and 0 <= y0 < y1 <= 1")
        if self.size[0] < 2 or self.size[1] < 2:
            raise ValueError(f"size {self.size}: at least 2x2 pixels")
        if self.kind not in KINDS:
            raise ValueError(f"kind {self.kind!r}: use one of {', '.join(KINDS)}")


def _unit(v: np.ndarray) -> np.ndarray:
    v = v - v.mean()
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def feature(image: np.ndarray, spec: KnnFeatures = KnnFeatures()) -> np.ndarray:
    """One image → its feature vector, float32 ``[D]`` (each part zero mean, unit norm)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image of shape {np.shape(image)}: need [H, W, 3] BGR or [H, W] grey")
    h, w = img.shape
    x0, y0, x1, y1 = spec.crop
    img = img[int(round(y0 * h)): max(int(round(y1 * h)), int(round(y0 * h)) + 1),
              int(round(x0 * w)): max(int(round(x1 * w)), int(round(x0 * w)) + 1)]
    small = cv2.resize(img, spec.size, interpolation=cv2.INTER_AREA).astype(np.float32)
    if spec.blur > 0:
        small = cv2.GaussianBlur(small, (0, 0), spec.blur)
    parts = []
    if spec.kind in ("pixel", "pixel+grad"):
        parts.append(_unit(small.ravel()))
    if spec.kind in ("grad", "pixel+grad"):
        gx = cv2.Sobel(small, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(small, cv2.CV_32F, 0, 1, ksize=3)
        parts.append(_unit(np.concatenate([gx.ravel(), gy.ravel()])))
    return np.concatenate(parts).astype(np.float32)


def features(images: Sequence[np.ndarray], spec: KnnFeatures = KnnFeatures()) -> np.ndarray:
    """Images → float32 ``[N, D]``."""
    return np.stack([feature(im, spec) for im in images]) if len(images) else np.zeros((0, 0), np.float32)


def neighbours(train: np.ndarray, query: np.ndarray, k: int, exclude_self: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``[M, k]`` into ``train`` of each query's k nearest, and their distances ``[M, k]``.

    ``exclude_self``: ``query`` is ``train`` itself and each sample may not be its own neighbour
    (leave-one-out).
    """
    d2 = (query * query).sum(1)[:, None] + (train * train).sum(1)[None, :] - 2.0 * query @ train.T
    d2 = np.maximum(d2, 0.0)
    if exclude_self:
        np.fill_diagonal(d2, np.inf)
    k = min(k, train.shape[0] - int(exclude_self))
    if k < 1:
        raise ValueError("nearest neighbours need at least one other training sample")
    idx = np.argpartition(d2, k - 1, axis=1)[:, :k]
    dist = np.take_along_axis(d2, idx, 1)
    order = np.argsort(dist, axis=1)
    idx, dist = np.take_along_axis(idx, order, 1), np.sqrt(np.take_along_axis(dist, order, 1))
    return idx, dist


def knn_values(labels: np.ndarray, idx: np.ndarray, dist: np.ndarray, weighting: str = "uniform") -> tuple[np.ndarray, np.ndarray]:
    """The neighbours' labels → value ``[M, J]`` (their (weighted) mean) and spread ``[M, J]``.

    ``weighting``: ``uniform`` or ``inverse`` (weights 1 / distance). The spread is the
    (weighted) standard deviation of the neighbours' labels about the value, rad.
    """
    lab = labels[idx]  # [M, k, J]
    if weighting == "uniform":
        w = np.ones(idx.shape, np.float64)
    elif weighting == "inverse":
        w = 1.0 / np.maximum(dist, 1e-6)
    else:
        raise ValueError(f"weighting {weighting!r}: use 'uniform' or 'inverse'")
    w = w / w.sum(1, keepdims=True)
    value = (w[:, :, None] * lab).sum(1)
    spread = np.sqrt((w[:, :, None] * (lab - value[:, None, :]) ** 2).sum(1))
    return value, spread


def fit_sigma(err: np.ndarray, spread: np.ndarray, target: float = 0.95) -> tuple[float, float]:
    """``(scale, floor)`` so that 2·σ, σ = scale·√(spread² + floor²), holds ``target`` of |err|.

    ``err``, ``spread``: ``[N]`` rad of one joint. The floor is the median |err| (a neighbour set
    that agrees can still be wrong); the scale is the smallest that holds the target share.
    """
    a = np.abs(np.asarray(err, np.float64))
    floor = max(float(np.median(a)), 1e-3)
    base = np.sqrt(np.asarray(spread, np.float64) ** 2 + floor ** 2)
    scale = float(np.quantile(a / (2.0 * base), target))
    return max(scale, 1e-3), floor


@dataclass
class KnnReader:
    """A fitted nearest-neighbour reader of one or more joints.

    Attributes:
        spec: the feature settings.
        k: neighbours per reading.
        weighting: ``uniform`` or ``inverse``.
        bank: feature vectors of the labelled images, ``[N, D]``.
        labels: their labels, rad ``[N, J]``.
        split: per joint, the reading that divides its two sides (each tendon of a joint drifts
            on its own), rad ``[J]``.
        offset: per side and joint, subtracted from the reading: the bank's newest samples'
            mean leave-one-out residual (where the rig is now against the bank's average), rad
            ``[2, J]`` (zeros: no level correction).
        scale, floor: per joint, σ = scale·√(spread² + floor²) (rad; :func:`fit_sigma`).
    """

    spec: KnnFeatures
    k: int
    weighting: str
    bank: np.ndarray
    labels: np.ndarray
    split: np.ndarray
    offset: np.ndarray
    scale: np.ndarray
    floor: np.ndarray

    def read_raw(self, feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Feature vectors ``[M, D]`` → the level-corrected value and the neighbours' spread, rad ``[M, J]``."""
        idx, dist = neighbours(self.bank, feats, self.k)
        v, spread = knn_values(self.labels, idx, dist, self.weighting)
        side = (v >= self.split[None, :]).astype(int)
        return v - np.take_along_axis(self.offset, side, 0), spread

    def read(self, feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Feature vectors ``[M, D]`` → value and σ, rad ``[M, J]``."""
        v, spread = self.read_raw(feats)
        return v, self.scale * np.sqrt(spread ** 2 + self.floor ** 2)

    def predict(self, images: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Images → value and σ, rad ``[M, J]``."""
        return self.read(features(images, self.spec))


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


def _core(feats, labels, spec, k, weighting, level, shrink, dedrift=0, iters=1) -> KnnReader:
    split = np.median(labels, axis=0)
    labels = dedrift_labels(feats, labels, k, weighting, dedrift, split, iters)
    off = shrink * level_offsets(feats, labels, k, weighting, level, split)
    j = labels.shape[1]
    return KnnReader(spec, k, weighting, feats, labels, split, off, np.ones(j), np.zeros(j))


def forward_residuals(feats: np.ndarray, labels: np.ndarray, spec: KnnFeatures, k: int, weighting: str,
                      level: int, shrink: float, window: int, horizon: int, origins: int,
                      dedrift: int = 0, iters: int = 1) -> tuple[np.ndarray, np.ndarray]:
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
        early = _core(feats[lo:p], labels[lo:p], spec, k, weighting, level, shrink, dedrift, iters)
        v, spread = early.read_raw(feats[p:p + horizon])
        errs.append(v - labels[p:p + horizon])
        spreads.append(spread)
    if not errs:
        return np.zeros((0, labels.shape[1])), np.zeros((0, labels.shape[1]))
    return np.concatenate(errs), np.concatenate(spreads)


def fit_knn(feats: np.ndarray, labels: np.ndarray, spec: KnnFeatures = KnnFeatures(), k: int = 3,
            weighting: str = "uniform", calib: int = 20, target: float = 0.95, level: int = 0,
            shrink: float = 1.0, window: int = 0, history: int = 1, dedrift: int = 0, iters: int = 1) -> KnnReader:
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
                                        dedrift, iters)
    if not len(err):
        idx, dist = neighbours(feats[n - w:], feats[n - w:], k, exclude_self=True)
        v, spread = knn_values(labels[n - w:], idx, dist, weighting)
        err = v - labels[n - w:]
    fits = [fit_sigma(err[:, j], spread[:, j], target) for j in range(labels.shape[1])]
    reader = _core(feats[n - w:], labels[n - w:], spec, k, weighting, level, shrink, dedrift, iters)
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
