"""The runtime joint sensor: a camera frame in, a value and a σ per joint out.

``JointSensor.load("sim" | "ccr-real" | path.pt)`` builds the checkpoint's model with the input
settings it was trained with; any frame size is accepted (the checkpoint's crop is in fractions
of the frame). σ is the network's own σ times the calibration scale fitted on held-out residuals
(:func:`i2j.learn.sigma_fit.calibrate`), so it is large where the image cannot tell the joint (tendon
slack) and honest on average; it never goes below the checkpoint's per-joint ``sigma_floor``.

The network runs on an engine (:mod:`i2j.sensor.engine`): ONNX Runtime on the checkpoint's
exported form (:mod:`i2j.sensor.exported`, made once on this machine and cached) where it is
installed, torch otherwise; ``sensor.engine`` says which. Preprocessing (:mod:`i2j.sensor.preprocess`)
and the serving chain after the network (:mod:`i2j.sensor.readout`) are numpy, the same on both;
nothing is traced or timed at load. Loaded from the cache, the sensor imports no torch.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from i2j.errors import CheckpointError, SensorError
from i2j.sensor.knn import KNN_ARCH, KnnReader, feature, small_feature
from i2j.sensor.preprocess import Preprocess, check_image
from i2j.sensor.readout import ReadOut

log = logging.getLogger(__name__)

#: how far the ONNX engine's served readings may be from torch's on the same frames, rad (values and σ)
ENGINE_TOLERANCE = 1e-5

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
    """Image → (value, σ) per joint, with the checkpoint's own preprocessing and calibration.

    ``net``: an engine (:mod:`i2j.sensor.engine`) or a torch ``JointNet`` (run by the torch
    engine); ``checkpoint``: the checkpoint's dict (its weights are not looked at).
    ``engine`` says which serves (``"onnx"`` or ``"torch"``); ``model`` is the torch module
    where torch serves, else None.
    """

    def __init__(self, net, checkpoint: dict, path: str | None = None) -> None:
        # arch "knn": no network (net None); the nearest-neighbour bank reads the frames (i2j.sensor.knn)
        self.knn = (KnnReader.from_dict(checkpoint.get("knn") or {}, len(checkpoint["joints"]), path or "checkpoint")
                    if checkpoint["arch"] == KNN_ARCH else None)
        if hasattr(net, "state_dict"):  # a torch module
            from i2j.sensor.engine import TorchEngine

            net = TorchEngine(net)
        self.net = net
        self.engine: str = "numpy" if self.knn is not None else net.name
        self.model = getattr(net, "model", None)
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

    # ---------------------------------------------------------------------------------------

    @classmethod
    def load(cls, name_or_path: str | os.PathLike, arch: str | None = None, engine: str = "auto",
             threads: int | None = None) -> "JointSensor":
        """From a shipped name (``sim``, ``ccr-real``) or a checkpoint path; ``arch`` to insist on one.

        ``engine``: ``"auto"`` (ONNX Runtime where it is installed, else torch), ``"onnx"`` or
        ``"torch"``. The ``onnx`` engine serves the checkpoint's exported form, made on the first
        load and cached (:mod:`i2j.sensor.exported`); a load from the cache imports no torch.
        ``threads``: the network's intra-op threads (None: the engine's default, see
        :mod:`i2j.sensor.engine`); :meth:`set_threads` changes it later. The engine concerns
        networks only: a nearest-neighbour checkpoint (numpy serves) loads whatever it says, also
        where ``engine="onnx"`` cannot run here.
        """
        from i2j.sensor.engine import resolve_engine

        p = resolve_model_path(name_or_path)
        try:
            if resolve_engine(engine) == "onnx":
                sensor = cls._load_onnx(p, arch, 1 if threads is None else threads, strict=engine == "onnx")
                if sensor is not None:
                    return sensor
        except SensorError as refused:  # the engine cannot serve here: refused unless no network needs it
            try:
                sensor = cls._load_torch(p, arch, threads)
            except Exception:
                raise refused from None  # the engine's one line, not the fallback's
            if sensor.knn is None:
                raise
            return sensor
        return cls._load_torch(p, arch, threads)

    @classmethod
    def _load_torch(cls, p: Path, arch: str | None, threads: int | None) -> "JointSensor":
        from i2j.sensor.checkpoint import load_checkpoint
        from i2j.sensor.engine import TorchEngine

        model, d = load_checkpoint(p, arch)
        return cls(None if model is None else TorchEngine(model, threads), d, str(p))

    @classmethod
    def _load_onnx(cls, p: Path, arch: str | None, threads: int, strict: bool) -> "JointSensor | None":
        """From the cached exported form, or export it first (torch imported only then). None
        where it cannot be exported here (no ``onnx`` package) and not ``strict``."""
        from i2j.sensor import exported
        from i2j.sensor.engine import OnnxEngine, exporter_available

        digest = exported.sha256(p)
        try:
            entry = exported.find(p, digest)
        except exported.CacheDamaged as e:
            log.warning("%s: refused, made again from the checkpoint", e)
            entry = None
        if entry is not None:
            _check_arch(entry.checkpoint, arch, p)
            return cls(OnnxEngine(entry.onnx, threads), entry.checkpoint, str(p))
        if not exporter_available():
            if strict:
                raise SensorError(f"{p} has no cached ONNX form here, and making one needs the onnx package: "
                                  "pip install -e \".[fast]\" (or onnx), or pass engine='torch'")
            log.info("%s: no cached ONNX form and no onnx package to make one: the torch engine serves", p)
            return None
        from i2j.sensor.checkpoint import load_checkpoint

        model, d = load_checkpoint(p, arch)
        if model is None:  # a nearest-neighbour checkpoint: no network to export (numpy serves)
            return cls(None, d, str(p))
        ref = cls(model, d, str(p))  # refuses an unfinished or damaged checkpoint before anything is written
        entry = exported.export(model, d, p, digest)
        sensor = cls(OnnxEngine(entry.onnx, threads), entry.checkpoint, str(p))
        worst = _engine_difference(sensor, ref)
        if worst <= ENGINE_TOLERANCE:
            return sensor
        exported.remove(entry)
        msg = (f"{p}: its ONNX export reads {worst:.2e} rad away from torch (more than {ENGINE_TOLERANCE:g}); "
               "pass engine='torch', and report it")
        if strict:
            raise CheckpointError(msg)
        log.warning("%s: the torch engine serves", msg)
        return ref

    @classmethod
    def from_checkpoint(cls, d: dict) -> "JointSensor":
        """From a checkpoint's dict in memory (no file: the torch engine serves)."""
        from i2j.sensor.checkpoint import model_from_checkpoint

        return cls(model_from_checkpoint(d), d, None)

    def torch_model(self):
        """The network as a torch ``JointNet`` (eval mode): the one torch serves, or, where ONNX
        Runtime serves, loaded from the checkpoint (imports torch); None for a sensor without
        either (for what looks inside the network, e.g. the evaluation report's feature maps)."""
        if self.model is not None:
            return self.model
        if getattr(self, "_torch_model", None) is None and self.path is not None:
            from i2j.sensor.checkpoint import load_checkpoint

            self._torch_model = load_checkpoint(self.path)[0]
        return getattr(self, "_torch_model", None)

    @property
    def threads(self) -> int:
        """The network's intra-op threads (torch: its process-wide setting; 1 for a nearest-neighbour
        sensor, which has no network)."""
        return 1 if self.net is None else self.net.threads

    def set_threads(self, n: int) -> None:
        """Run the network on ``n`` intra-op threads from now on (torch: process-wide)."""
        if self.net is not None:
            self.net = self.net.with_threads(n)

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
        v, ls = self.net(self.preprocess.array(b))
        return self.readout(v.astype(np.float64), np.exp(ls).astype(np.float64))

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
        return f"JointSensor(arch={self.arch!r}, joints={self.joints}, path={self.path!r}, engine={self.engine!r})"


def _check_arch(ckpt: dict, arch: str | None, path: Path) -> None:
    """Refuse a cached checkpoint of another architecture than ``arch`` (as a load of the .pt does)."""
    if arch is None:
        return
    from i2j.sensor.architectures import canonical_arch

    if canonical_arch(arch) != canonical_arch(str(ckpt["arch"])):
        raise CheckpointError(f"{path} holds a {ckpt['arch']!r} model, not {arch!r}: pass the matching --arch "
                              "or another checkpoint")


def _engine_difference(a: "JointSensor", b: "JointSensor") -> float:
    """The largest difference (rad) between two sensors' served values and σ on a few random
    frames: a fresh export is checked against its torch model before it serves."""
    pre = a.preprocess
    x = np.random.default_rng(0).integers(0, 256, (4, pre.height, pre.width, 3), np.uint8)
    (v1, s1), (v2, s2) = a.predict_prepared(x), b.predict_prepared(x)
    worst = max(float(np.abs(v1 - v2).max()), float(np.abs(s1 - s2).max()))
    return worst if np.isfinite(worst) else float("inf")
