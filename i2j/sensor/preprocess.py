"""From a camera frame to the network's input tensor, with the settings the checkpoint carries.

A frame of any size is accepted: an optional crop (fractions of the frame, so it means the same
region at 480×330 and at 1080×720), then a resize to the model's input size, then ``/ 255`` — or, with ``equalize``, an intensity map fitted to each image,
so that a change of exposure gives nearly the same input: ``"rank"`` (:func:`rank_equalize`, each
channel's pixels replaced by their ranks: invariant to any increasing map) or ``"gamma"``
(:func:`auto_gamma`, each channel raised to the power that puts its median at 0.5: invariant to
a power law, the paper's gamma change) — then an optional per-channel mean/std. The paper's setting is the whole frame, 300×300,
nearest-neighbour, ``/ 255``, RGB.

Two ends to one computation: :meth:`Preprocess.array` (numpy, what the sensor serves on either
engine, no torch) and :meth:`Preprocess.tensor` (a torch tensor, for training); both float32 and
equal to the bit.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Sequence

import cv2
import numpy as np

from i2j.errors import SensorError

_INTERP = {"nearest": cv2.INTER_NEAREST, "area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR}


@dataclass(frozen=True)
class Preprocess:
    """Resize and normalisation settings (stored in every checkpoint).

    Attributes:
        width, height: the network's input size, pixels.
        interpolation: ``nearest`` (the paper's), ``area`` or ``linear``.
        crop: ``(x0, y0, x1, y1)`` as fractions of the frame's width and height, or None for
            the whole frame.
        color: channel order fed to the network, ``rgb`` or ``bgr``.
        mean, std: per-channel normalisation applied after ``/ 255`` (None: none).
        equalize: ``"none"``, ``"rank"`` or ``"gamma"``: the intensity map in place of ``/ 255``
            (``"none"`` for checkpoints made before the option; the training cache and
            :meth:`batch_uint8` hold the image before it, so an augmentation perturbs it first,
            as the camera would).
    """

    width: int = 300
    height: int = 300
    interpolation: str = "nearest"
    crop: tuple[float, float, float, float] | None = None
    color: str = "rgb"
    mean: tuple[float, float, float] | None = None
    std: tuple[float, float, float] | None = None
    equalize: str = "none"

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ValueError(f"input size {self.width}x{self.height} is too small (at least 8x8)")
        if self.interpolation not in _INTERP:
            raise ValueError(f"interpolation {self.interpolation!r}: use one of {sorted(_INTERP)}")
        if self.equalize not in EQUALIZE:
            raise ValueError(f"equalize {self.equalize!r}: use one of {', '.join(EQUALIZE)}")
        if self.color not in ("rgb", "bgr"):
            raise ValueError(f"color {self.color!r}: use 'rgb' or 'bgr'")
        if self.crop is not None:
            x0, y0, x1, y1 = self.crop
            if not (0 <= x0 < x1 <= 1 and 0 <= y0 < y1 <= 1):
                raise ValueError(f"crop {self.crop}: need 0 <= x0 < x1 <= 1 and 0 <= y0 < y1 <= 1")

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("crop", "mean", "std"):
            if d[k] is not None:
                d[k] = [float(v) for v in d[k]]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Preprocess":
        d = dict(d)
        for k in ("crop", "mean", "std"):
            if d.get(k) is not None:
                d[k] = tuple(float(v) for v in d[k])
        d["equalize"] = str(d.get("equalize", "none"))
        return cls(**d)

    # ---------------------------------------------------------------------------------------

    def image(self, image: np.ndarray, what: str = "image") -> np.ndarray:
        """One BGR uint8 frame [H, W, 3] → uint8 [height, width, 3] in the network's channel order."""
        check_image(image, what)
        if self.crop is not None:
            h, w = image.shape[:2]
            x0, y0, x1, y1 = self.crop
            image = image[int(round(y0 * h)) : max(int(round(y1 * h)), int(round(y0 * h)) + 1),
                          int(round(x0 * w)) : max(int(round(x1 * w)), int(round(x0 * w)) + 1)]
        if image.shape[1] != self.width or image.shape[0] != self.height:
            image = cv2.resize(image, (self.width, self.height), interpolation=_INTERP[self.interpolation])
        if self.color == "rgb":
            image = image[:, :, ::-1]
        return np.ascontiguousarray(image)

    def batch_uint8(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Frames → uint8 array [N, height, width, 3] (what a training cache stores)."""
        if len(images) == 0:
            return np.zeros((0, self.height, self.width, 3), np.uint8)
        return np.stack([self.image(im, f"image {i}") for i, im in enumerate(images)])

    def array(self, batch_uint8: np.ndarray) -> np.ndarray:
        """uint8 [N, H, W, 3] → float32 [N, 3, H, W] (C-contiguous), normalised: the engines' input."""
        x = self.unit(batch_uint8)
        if self.mean is not None:
            x -= np.asarray(self.mean, np.float32).reshape(1, 3, 1, 1)
        if self.std is not None:
            x /= np.asarray(self.std, np.float32).reshape(1, 3, 1, 1)
        return x

    def unit(self, batch_uint8: np.ndarray) -> np.ndarray:
        """uint8 [N, H, W, 3] → float32 [N, 3, H, W] in [0, 1]: ``/ 255`` or the ``equalize`` map."""
        b = batch_uint8
        if self.equalize == "gamma":
            return np.ascontiguousarray(auto_gamma(b).transpose(0, 3, 1, 2))
        if self.equalize == "rank":
            b = rank_equalize(b)
        x = np.ascontiguousarray(b.transpose(0, 3, 1, 2), dtype=np.float32)
        x *= np.float32(1.0 / 255.0)
        return x

    def tensor(self, batch_uint8):
        """uint8 [N, H, W, 3] (numpy or torch) → torch float32 [N, 3, H, W] (channels-last in
        memory), normalised (training's end; the sensor serves :meth:`array`)."""
        import torch

        if self.equalize != "none":
            x = torch.from_numpy(self.unit(np.asarray(batch_uint8)))
        else:
            x = torch.as_tensor(batch_uint8).permute(0, 3, 1, 2).float().mul_(1.0 / 255.0)
        if self.mean is not None:
            x = x - torch.tensor(self.mean).view(1, 3, 1, 1)
        if self.std is not None:
            x = x / torch.tensor(self.std).view(1, 3, 1, 1)
        return x.contiguous(memory_format=torch.channels_last)

    def __call__(self, images: Sequence[np.ndarray]):
        """Frames → :meth:`tensor` (torch)."""
        return self.tensor(self.batch_uint8(images))


#: the intensity maps of :attr:`Preprocess.equalize`
EQUALIZE = ("none", "rank", "gamma")
#: where :func:`auto_gamma` puts each channel's median (on the 0…1 scale)
GAMMA_MEDIAN = 0.5


def auto_gamma(batch_uint8: np.ndarray, median: float = GAMMA_MEDIAN) -> np.ndarray:
    """uint8 [N, H, W, 3] → float32 [N, H, W, 3] in [0, 1]: each channel of each image ``(v / 255) ** p``
    with ``p`` putting its lower median level ``m`` at ``median`` (``m`` held to 1…254). A power law
    ``255 (v / 255) ** k`` moves ``m`` by the same law, so the result is unchanged but for rounding."""
    b = np.asarray(batch_uint8, np.uint8)
    n, h, w, c = b.shape
    out = np.empty(b.shape, np.float32)
    if n == 0:
        return out
    planes = b.transpose(0, 3, 1, 2).reshape(n * c, h * w)
    m = np.partition(planes, (h * w - 1) // 2, axis=1)[:, (h * w - 1) // 2].astype(np.float64)
    p = np.log(median) / np.log(np.clip(m, 1, 254) / 255.0)
    lut = ((np.arange(256) / 255.0)[None, :] ** p[:, None]).astype(np.float32)
    x = np.take_along_axis(lut, planes.astype(np.int64), 1)
    return np.ascontiguousarray(x.reshape(n, c, h, w).transpose(0, 2, 3, 1))


def rank_equalize(batch_uint8: np.ndarray) -> np.ndarray:
    """uint8 [N, H, W, 3] → uint8 [N, H, W, 3]: in each image, each channel's pixels replaced by
    their mid-rank in that channel, ``(below + ties / 2) / (H·W) · 255`` (ties share one value), so
    an increasing map of the intensities leaves the result unchanged wherever it keeps levels apart."""
    b = np.asarray(batch_uint8, np.uint8)
    n, h, w, c = b.shape
    if n == 0:
        return b.copy()
    planes = b.transpose(0, 3, 1, 2).reshape(n * c, h * w)
    keys = planes + (np.arange(n * c, dtype=np.int64) * 256)[:, None]
    hist = np.bincount(keys.ravel(), minlength=n * c * 256).reshape(n * c, 256)
    lut = np.rint((2 * np.cumsum(hist, 1) - hist) * (127.5 / (h * w))).clip(0, 255).astype(np.uint8)
    out = np.take_along_axis(lut, planes.astype(np.int64), 1)
    return np.ascontiguousarray(out.reshape(n, c, h, w).transpose(0, 2, 3, 1))


PAPER = Preprocess(300, 300, "nearest", None, "rgb")


def check_image(image: object, what: str = "image") -> None:
    """Raise :class:`SensorError` unless ``image`` is a BGR uint8 array [H, W, 3]."""
    if not isinstance(image, np.ndarray):
        raise SensorError(f"{what} is a {type(image).__name__}, not a numpy array: pass a BGR uint8 frame [H, W, 3]")
    if image.dtype != np.uint8:
        raise SensorError(f"{what} has dtype {image.dtype}: pass a BGR uint8 frame [H, W, 3] (convert with "
                          "np.clip(x, 0, 255).astype(np.uint8))")
    if image.ndim != 3 or image.shape[2] != 3:
        raise SensorError(f"{what} has shape {image.shape}: pass a 3-channel BGR frame [H, W, 3] "
                          "(grey: cv2.cvtColor(img, cv2.COLOR_GRAY2BGR); BGRA: cv2.COLOR_BGRA2BGR)")
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise SensorError(f"{what} has shape {image.shape}: too small to be a camera frame")
