"""The nearest-neighbour reader's apply side: a joint value from the labelled images that look most alike.

The simplest reader of the real photographs, and the baseline every recipe is judged against
(docs/journal/backtest.md): each image becomes a short vector (grey, cropped, area-resized,
zero mean, unit norm), and a query reads the mean label of its ``k`` nearest vectors (Euclidean).
Its σ comes from the neighbours' spread, √(spread² + floor²) times a scale fitted on forward
errors (:mod:`i2j.learn.knn_fit`, which also fits the bank: de-drifted labels, adaptation).
As a checkpoint (arch ``knn``) the bank, its labels and the fitted numbers are stored as plain
arrays; :class:`i2j.sensor.JointSensor` serves it through the same read-out as the networks.

Pure numpy and OpenCV; images are BGR uint8 ``[H, W, 3]`` (or grey ``[H, W]``), labels rad
``[N, J]``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import cv2
import numpy as np

from i2j.errors import CheckpointError

#: The architecture name of a nearest-neighbour checkpoint.
KNN_ARCH = "knn"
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

    def to_dict(self) -> dict:
        return {"crop": [float(v) for v in self.crop], "size": [int(v) for v in self.size], "kind": self.kind,
                "blur": float(self.blur)}

    @classmethod
    def from_dict(cls, d: dict) -> "KnnFeatures":
        return cls(tuple(float(v) for v in d["crop"]), tuple(int(v) for v in d["size"]), str(d["kind"]),
                   float(d.get("blur", 0.0)))


def _unit(v: np.ndarray) -> np.ndarray:
    v = v - v.mean()
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def small_image(image: np.ndarray, spec: KnnFeatures = KnnFeatures()) -> np.ndarray:
    """One image (BGR uint8 ``[H, W, 3]`` or grey ``[H, W]``) → grey, its crop area-resized to
    ``spec.size``, uint8 ``[h, w]`` (grey first, as issue 16's baseline reads)."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image of shape {np.shape(image)}: need [H, W, 3] BGR or [H, W] grey")
    h, w = img.shape
    x0, y0, x1, y1 = spec.crop
    img = img[int(round(y0 * h)): max(int(round(y1 * h)), int(round(y0 * h)) + 1),
              int(round(x0 * w)): max(int(round(x1 * w)), int(round(x0 * w)) + 1)]
    if img.shape[1] != spec.size[0] or img.shape[0] != spec.size[1]:
        img = cv2.resize(img, spec.size, interpolation=cv2.INTER_AREA)
    return img


def small_feature(small: np.ndarray, spec: KnnFeatures = KnnFeatures()) -> np.ndarray:
    """A :func:`small_image` → its feature vector, float32 ``[D]`` (each part zero mean, unit
    norm). A BGR ``small`` (a frame prepared by :class:`i2j.sensor.preprocess.Preprocess` with
    the same crop and size, area) is made grey here: resized before grey, it can differ from
    :func:`feature` of the frame by the rounding of one grey level."""
    small = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY) if small.ndim == 3 else small
    small = small.astype(np.float32)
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


def feature(image: np.ndarray, spec: KnnFeatures = KnnFeatures()) -> np.ndarray:
    """One image → its feature vector, float32 ``[D]``: grey, crop, area resize, zero mean, unit norm."""
    return small_feature(small_image(image, spec), spec)


def features(images: Sequence[np.ndarray], spec: KnnFeatures = KnnFeatures()) -> np.ndarray:
    """Images → float32 ``[N, D]``."""
    return np.stack([feature(im, spec) for im in images]) if len(images) else np.zeros((0, 0), np.float32)


def neighbours(train: np.ndarray, query: np.ndarray, k: int, exclude_self: bool = False,
               trim: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``[M, k]`` into ``train`` of each query's k nearest, and their distances ``[M, k]``.

    ``exclude_self``: ``query`` is ``train`` itself and each sample may not be its own neighbour
    (leave-one-out; never trimmed). ``trim``: the share of the largest squared element
    differences each pair leaves out of its distance (0: plain Euclidean), so a part of the frame
    that changed (an occlusion) does not pick the neighbours.
    """
    if trim > 0 and not exclude_self:
        return _trimmed_neighbours(train, query, k, trim)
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


def _trimmed_neighbours(train: np.ndarray, query: np.ndarray, k: int, trim: float, chunk: int = 32):
    if not 0 < trim < 1:
        raise ValueError(f"trim {trim}: a share in [0, 1)")
    k = min(k, train.shape[0])
    if k < 1:
        raise ValueError("nearest neighbours need at least one training sample")
    keep = max(1, int(round((1.0 - trim) * train.shape[1])))
    d2 = np.empty((len(query), len(train)))
    for a in range(0, len(query), chunk):
        sq = (query[a:a + chunk, None, :] - train[None, :, :]) ** 2  # [m, N, D]
        d2[a:a + chunk] = np.partition(sq, keep - 1, axis=2)[:, :, :keep].sum(2)
    idx = np.argsort(d2, axis=1, kind="stable")[:, :k]
    return idx, np.sqrt(np.take_along_axis(d2, idx, 1))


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
        scale, floor: per joint, σ = scale·√(spread² + floor²) (rad; :func:`i2j.learn.knn_fit.fit_sigma`).
        trim: share of the largest squared feature differences a query's distance leaves out
            (:func:`neighbours`; 0: Euclidean).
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
    trim: float = 0.0

    def read_raw(self, feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Feature vectors ``[M, D]`` → the level-corrected value and the neighbours' spread, rad ``[M, J]``."""
        idx, dist = neighbours(self.bank, feats, self.k, trim=self.trim)
        v, spread = knn_values(self.labels, idx, dist, self.weighting)
        side = (v >= self.split[None, :]).astype(int)
        return v - np.take_along_axis(self.offset, side, 0), spread

    def read_base(self, feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Feature vectors ``[M, D]`` → value and σ before its scale, √(spread² + floor²), rad ``[M, J]``."""
        v, spread = self.read_raw(feats)
        return v, np.sqrt(spread ** 2 + self.floor ** 2)

    def read(self, feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Feature vectors ``[M, D]`` → value and σ, rad ``[M, J]``."""
        v, base = self.read_base(feats)
        return v, self.scale * base

    def predict(self, images: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Images → value and σ, rad ``[M, J]``."""
        return self.read(features(images, self.spec))

    def to_dict(self) -> dict:
        """The reader as plain numbers and arrays (what a checkpoint's ``knn`` entry holds; the
        caller may turn the arrays into tensors). σ's scale is not in it: a checkpoint keeps it
        as each joint's ``calibration.sigma_scale``."""
        return {"features": self.spec.to_dict(), "k": int(self.k), "weighting": self.weighting,
                "bank": np.asarray(self.bank, np.float32), "labels": np.asarray(self.labels, np.float64),
                "split": [float(v) for v in self.split], "offset": np.asarray(self.offset, np.float64).tolist(),
                "floor": [float(v) for v in self.floor], "trim": float(self.trim)}

    @classmethod
    def from_dict(cls, d: dict, n_joints: int, where: str = "checkpoint") -> "KnnReader":
        """The reader of a checkpoint's ``knn`` entry (arrays or tensors), scale 1; refuses a
        damaged one with :class:`CheckpointError`."""
        try:
            spec = KnnFeatures.from_dict(d["features"])
            bank = np.asarray(d["bank"], np.float32)
            labels = np.asarray(d["labels"], np.float64)
            split, offset, floor = (np.asarray(d[k], np.float64) for k in ("split", "offset", "floor"))
            k, weighting, trim = int(d["k"]), str(d["weighting"]), float(d.get("trim", 0.0))
        except (KeyError, TypeError, ValueError) as e:
            raise CheckpointError(f"{where}: its nearest-neighbour bank is damaged ({type(e).__name__}: {e}): "
                                  "train it again with 'i2j train --arch knn'") from None
        d_feat = spec.size[0] * spec.size[1] * {"pixel": 1, "grad": 2, "pixel+grad": 3}[spec.kind]
        ok = (bank.ndim == 2 and bank.shape[1] == d_feat and len(bank) >= 1 and labels.shape == (len(bank), n_joints)
              and split.shape == (n_joints,) and offset.shape == (2, n_joints) and floor.shape == (n_joints,)
              and k >= 1 and weighting in ("uniform", "inverse") and 0 <= trim < 1 and np.isfinite(bank).all()
              and np.isfinite(labels).all())
        if not ok:
            raise CheckpointError(f"{where}: its nearest-neighbour bank does not fit (bank {bank.shape}, labels "
                                  f"{labels.shape}, {n_joints} joints, {d_feat} features): the file is damaged or "
                                  "not from 'i2j train --arch knn'")
        return cls(spec, k, weighting, bank, labels, split, offset, np.ones(n_joints), floor, trim)
