"""The runtime joint sensor: a camera frame in, a value and a σ per joint out.

``JointSensor.load("sim" | "ccr-real" | path.pt)`` builds the checkpoint's model with the input
settings it was trained with; any frame size is accepted (the checkpoint's crop is in fractions
of the frame). σ is the network's own σ times the calibration scale fitted on held-out residuals
(:func:`i2j.learn.sigma_fit.calibrate`), so it is large where the image cannot tell the joint (tendon
slack) and honest on average; it never goes below the checkpoint's per-joint ``sigma_floor``.

Fast path: inference mode, channels-last memory, and — only where it measurably helps on this
machine — a traced and frozen TorchScript form (batch norm folded into the convolutions), timed
against the plain module at load and kept only when faster and numerically equal; otherwise the
plain module runs.
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from i2j.sensor.checkpoint import load_checkpoint, model_from_checkpoint
from i2j.errors import CheckpointError, SensorError
from i2j.sensor.knn import KNN_ARCH, KnnReader, feature, small_feature
from i2j.sensor.models import JointNet
from i2j.sensor.preprocess import Preprocess, check_image
from i2j.sensor.readout import ReadOut

#: σ (rad) above which a reading is blind (the camera cannot tell the joint there: tendon slack),
#: for a checkpoint without its own ``blind_sigma``. The loop's filter counts such a reading as one
#: in 30 frames (estimation's ``wide_sigma``); controller.blind names the stricter thresholds of
#: acting on an estimate and of calibration's frame selection.
BLIND_SIGMA = 0.2

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
SHIPPED = ("sim", "ccr-real")


@dataclass(frozen=True)
class Measurement:
    """One sensor reading.

    Attributes:
        t: the *image* time, s (the frame's capture time, not when it was computed).
        q: value per joint name, rad.
        sigma: one-standard-deviation uncertainty per joint name, rad.
        frame_index: the frame's index.
        latency: seconds the sensor spent on this frame (preprocessing + network).
    """

    t: float
    q: dict[str, float]
    sigma: dict[str, float]
    frame_index: int
    latency: float


def resolve_model_path(name_or_path: str | os.PathLike) -> Path:
    """A shipped model name (``sim``, ``ccr-real``) or a path → the checkpoint file."""
    s = str(name_or_path)
    if s in SHIPPED:
        p = WEIGHTS_DIR / f"{s}.pt"
        if not p.is_file():
            raise CheckpointError(f"the shipped model {s!r} is not in this install ({p.name} missing): "
                                  "rebuild it with scripts/train_shipped.sh, or pass a .pt path")
        return p
    p = Path(s)
    if not p.is_file():
        raise CheckpointError(f"model {s!r} is neither a shipped name ({', '.join(SHIPPED)}) nor an existing .pt file")
    return p


class JointSensor:
    """Image → (value, σ) per joint, with the checkpoint's own preprocessing and calibration."""

    def __init__(self, model: JointNet | None, checkpoint: dict, path: str | None = None, fast: bool = True) -> None:
        # arch "knn": no network; the nearest-neighbour bank reads the prepared frames (i2j.sensor.knn)
        self.knn = (KnnReader.from_dict(checkpoint.get("knn") or {}, len(checkpoint["joints"]), path or "checkpoint")
                    if checkpoint["arch"] == KNN_ARCH else None)
        self.model = model.eval() if model is not None else None
        self.path = path
        self.checkpoint = {k: v for k, v in checkpoint.items() if k not in ("state_dict", "train_state")}
        self.joints: list[str] = list(checkpoint["joints"])
        self.arch: str = str(checkpoint["arch"])
        self.preprocess = Preprocess.from_dict(checkpoint["preprocess"])
        cal = checkpoint.get("calibration") or {}
        if checkpoint.get("train_state") and not cal:
            # written after an epoch of a run that has not finished: σ is the network's raw σ,
            # uncalibrated and floored at one tick, so its readings would look surer than they are
            ts = checkpoint["train_state"]
            total = (checkpoint.get("config") or {}).get("epochs", "?")
            raise CheckpointError(f"{path or 'checkpoint'} is from an unfinished training (epoch {ts.get('epoch', '?')} "
                                  f"of {total}; σ not calibrated yet): finish it with 'i2j train ... --resume'")
        # the serving chain (slack inversion, value map, coupled map, σ scale, bands, floor), checked once
        self.readout = ReadOut(cal, self.joints, path or "checkpoint")
        self.sigma_scale, self.sigma_floor, self.sigma_bins = (self.readout.sigma_scale, self.readout.sigma_floor,
                                                                self.readout.sigma_bins)
        #: σ (rad) above which a reading says the camera cannot tell the joint here (a blind reading)
        self.blind_sigma = checkpoint.get("blind_sigma", BLIND_SIGMA)
        if not (isinstance(self.blind_sigma, (int, float)) and 0 < self.blind_sigma < float("inf")):
            raise CheckpointError(f"{path or 'checkpoint'}: blind_sigma {self.blind_sigma!r} is not a positive number "
                                  "of rad: the file is damaged or not from 'i2j train'")
        self.blind_sigma = float(self.blind_sigma)
        self._run = self.model
        self.compiled = "plain" if self.knn is None else "numpy"
        if self.model is not None:
            self.model = self._run = self.model.to(memory_format=torch.channels_last)
            if fast:
                self._try_trace()

    # ---------------------------------------------------------------------------------------

    @classmethod
    def load(cls, name_or_path: str | os.PathLike, fast: bool = True, arch: str | None = None) -> "JointSensor":
        """From a shipped name (``sim``, ``ccr-real``) or a checkpoint path; ``arch`` to insist on one."""
        p = resolve_model_path(name_or_path)
        model, d = load_checkpoint(p, arch)
        return cls(model, d, str(p), fast)

    @classmethod
    def from_checkpoint(cls, d: dict, fast: bool = True) -> "JointSensor":
        return cls(model_from_checkpoint(d), d, None, fast)

    def _try_trace(self) -> None:
        """Keep a frozen TorchScript trace only if it is faster here and gives the same numbers."""
        x = self.preprocess.tensor(np.zeros((1, self.preprocess.height, self.preprocess.width, 3), np.uint8))
        with torch.inference_mode():
            t0 = time.perf_counter()
            ref = self.model(x)
            if time.perf_counter() - t0 > 0.05:  # a big model: tracing costs more than it can save
                return
        try:
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # torch.jit's deprecation notes: the trace is timed, not trusted
                traced = torch.jit.freeze(torch.jit.trace(self.model, x, check_trace=False))
                traced = torch.jit.optimize_for_inference(traced)
        except Exception:
            return
        xs = self.preprocess.tensor(np.random.default_rng(0).integers(0, 256, (1, self.preprocess.height,
                                                                             self.preprocess.width, 3), np.uint8))

        def timeit(f, n=30):
            with torch.inference_mode():
                for _ in range(5):
                    f(xs)
                ts = []
                for _ in range(n):
                    t = time.perf_counter()
                    f(xs)
                    ts.append(time.perf_counter() - t)
            return float(np.median(ts))

        try:
            with torch.inference_mode():
                a, b = self.model(xs), traced(xs)
            if not all(torch.allclose(u, v, rtol=1e-3, atol=1e-4) for u, v in zip(a, b)):
                return
            t_plain, t_trace = timeit(self.model), timeit(traced)
        except Exception:
            return
        if t_trace < 0.95 * t_plain:
            self._run, self.compiled = traced, "torchscript-frozen"

    # ---------------------------------------------------------------------------------------

    def predict(self, images: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """BGR uint8 frames [H, W, 3] (any size) → ``(values [N, J], sigma [N, J])``, rad."""
        if isinstance(images, np.ndarray) and images.ndim == 3:
            raise SensorError("predict takes a list of frames; for one frame pass [frame] or use measure(frame)")
        if len(images) == 0:
            j = len(self.joints)
            return np.zeros((0, j)), np.zeros((0, j))
        if self.knn is not None:  # the bank's own features of the whole frame (grey first)
            for i, im in enumerate(images):
                check_image(im, f"image {i}")
            return self.readout(*self.knn.read_base(np.stack([feature(im, self.knn.spec) for im in images])))
        # checks every frame (check_image) on the way
        return self.predict_prepared(self.preprocess.batch_uint8(images))

    def predict_prepared(self, batch_uint8: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frames already through ``self.preprocess.batch_uint8`` (uint8 ``[N, height, width, 3]``,
        cropped, resized and in the network's channel order) → ``(values [N, J], sigma [N, J])``,
        rad, exactly as :meth:`predict` gives for the original frames (``predict`` calls this).
        Lets a caller prepare the next batch elsewhere (another thread) while the network runs."""
        b = batch_uint8
        want = (self.preprocess.height, self.preprocess.width, 3)
        if not isinstance(b, np.ndarray) or b.dtype != np.uint8 or b.ndim != 4 or b.shape[1:] != want:
            got = f"{b.dtype} {b.shape}" if isinstance(b, np.ndarray) else type(b).__name__
            raise SensorError(f"predict_prepared takes uint8 [N, {want[0]}, {want[1]}, 3] as preprocess.batch_uint8 "
                              f"returns, got {got}: pass the raw frames to predict instead")
        if len(b) == 0:
            j = len(self.joints)
            return np.zeros((0, j)), np.zeros((0, j))
        if self.knn is not None:  # prepared frames are resized before grey: see i2j.sensor.knn.small_feature
            feats = np.stack([small_feature(im, self.knn.spec) for im in b])
            return self.readout(*self.knn.read_base(feats))
        x = self.preprocess.tensor(b)
        with torch.inference_mode():
            v, ls = self._run(x)
        return self.readout(v.double().numpy(), torch.exp(ls).double().numpy())

    @property
    def blind_zones(self) -> dict[str, list[tuple[float, float]]]:
        """``{joint: [(lo, hi), ...]}`` (rad; ``lo`` may be −inf, ``hi`` +inf): where the picture
        cannot tell the joint (tendon slack), as the checkpoint's slack calibration says
        (``i2j train --slack``); a reading there is a wide posterior, not a measurement. Empty
        for a model trained without slack zones."""
        return self.readout.blind_zones

    def measure(self, frame) -> Measurement:
        """A :class:`rig.frame.Frame` (``image``, ``t``, ``index``) → :class:`Measurement`."""
        t0 = time.perf_counter()
        image = getattr(frame, "image", None)
        if image is None:
            raise SensorError(f"measure takes a rig Frame (image, t, index), got {type(frame).__name__}")
        v, s = self.predict([image])
        lat = time.perf_counter() - t0
        return Measurement(t=float(frame.t), q={j: float(v[0, k]) for k, j in enumerate(self.joints)},
                           sigma={j: float(s[0, k]) for k, j in enumerate(self.joints)},
                           frame_index=int(frame.index), latency=lat)

    def __repr__(self) -> str:
        return f"JointSensor(arch={self.arch!r}, joints={self.joints}, path={self.path!r}, run={self.compiled})"
