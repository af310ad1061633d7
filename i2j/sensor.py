"""The runtime joint sensor: a camera frame in, a value and a σ per joint out.

``JointSensor.load("sim" | "ccr-real" | path.pt)`` builds the checkpoint's model with the input
settings it was trained with; any frame size is accepted (the checkpoint's crop is in fractions
of the frame). σ is the network's own σ times the calibration scale fitted on held-out residuals
(:func:`i2j.train.calibrate`), so it is large where the image cannot tell the joint (tendon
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

from i2j.checkpoint import load_checkpoint, model_from_checkpoint
from i2j.errors import CheckpointError, SensorError
from i2j.models import JointNet
from i2j.preprocess import Preprocess
from i2j.coupled_map import apply_coupled_map, check_coupled_map
from i2j.slack import SlackReader, check_slack_calibration
from i2j.value_map import apply_value_map, check_value_map

#: The least σ any joint reports, rad: about one Dynamixel encoder tick (2π/4096 ≈ 1.5e-3 rad).
#: Checkpoints carry a larger per-joint ``sigma_floor`` (see i2j.train SIGMA_FLOOR_FRACTION).
SIGMA_FLOOR_RAD = 1e-3

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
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

    def __init__(self, model: JointNet, checkpoint: dict, path: str | None = None, fast: bool = True) -> None:
        self.model = model.eval()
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
        self.sigma_scale = np.array([float((cal.get(j) or {}).get("sigma_scale", 1.0)) for j in self.joints])
        # σ never collapses: a checkpoint's own floor (i2j.train SIGMA_FLOOR_*), else one encoder tick
        self.sigma_floor = np.array([float((cal.get(j) or {}).get("sigma_floor", SIGMA_FLOOR_RAD)) for j in self.joints])
        # per band of the predicted value (i2j.train.calibrate bins): large where the joint is unreadable
        self.sigma_bins = [(cal.get(j) or {}).get("sigma_bins") for j in self.joints]
        # as arrays once, checked here rather than on every frame: [(joint column, inner edges [B-1] rad, factors [B])]
        self._bands = []
        for k, (j, bins) in enumerate(zip(self.joints, self.sigma_bins)):
            if not bins:
                continue
            edges, factor = np.asarray(bins["edges"], float), np.asarray(bins["factor"], float)
            if (edges.ndim != 1 or factor.shape != (len(edges) + 1,) or np.any(np.diff(edges) < 0)
                    or not np.all(np.isfinite(factor) & (factor > 0))):
                raise CheckpointError(f"{path or 'checkpoint'}: joint {j}'s sigma_bins are malformed ({len(edges)} "
                                      f"edges, {factor.size} factors; need sorted edges and one more positive "
                                      "factor): the file is damaged or not from 'i2j train'")
            self._bands.append((k, edges, factor))
        # the reading's monotone correction fitted on held-out frames (i2j.value_map), before the bands
        self._maps = [(k, *check_value_map(cal[j]["value_map"], f"{path or 'checkpoint'}: joint {j}'s value_map"))
                      for k, j in enumerate(self.joints) if (cal.get(j) or {}).get("value_map")]
        # a joint's reading corrected by two joints' readings (i2j.coupled_map), after the value maps:
        # [(joint column, other joint column, other knots, knots, correction)]
        self._coupled = [(k, *check_coupled_map(cal[j]["coupled_map"], self.joints,
                                                f"{path or 'checkpoint'}: joint {j}'s coupled_map"))
                         for k, j in enumerate(self.joints) if (cal.get(j) or {}).get("coupled_map")]
        # joints read through their visible coordinate (i2j.slack): map, inversion, then scale and bands
        self._slack = [(k, SlackReader(check_slack_calibration(cal[j]["slack"], f"{path or 'checkpoint'}: joint {j}'s slack")))
                       for k, j in enumerate(self.joints) if (cal.get(j) or {}).get("slack")]
        bad = [j for j, s, f in zip(self.joints, self.sigma_scale, self.sigma_floor)
               if not (np.isfinite(s) and s > 0 and np.isfinite(f) and f > 0)]
        if bad:
            raise CheckpointError(f"{path or 'checkpoint'}: joint(s) {bad} have a sigma_scale or sigma_floor that "
                                  "is not a positive number: the file is damaged or not from 'i2j train'")
        self.model = self.model.to(memory_format=torch.channels_last)
        self._run = self.model
        self.compiled = "plain"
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
        x = self.preprocess.tensor(b)
        with torch.inference_mode():
            v, ls = self._run(x)
        values = v.double().numpy()
        raw_sigma = torch.exp(ls).double().numpy()
        sigma = raw_sigma * self.sigma_scale
        for j, reader in self._slack:
            values[:, j], sq = reader(values[:, j], raw_sigma[:, j])
            sigma[:, j] = sq * self.sigma_scale[j]
        for j, knots_x, knots_y in self._maps:
            values[:, j] = apply_value_map(values[:, j], knots_x, knots_y)
        if self._coupled:  # every joint's correction from the same readings
            served = values.copy()
            for j, o, ko, k, c in self._coupled:
                values[:, j] = apply_coupled_map(served[:, j], served[:, o], ko, k, c)
        for j, edges, factor in self._bands:
            sigma[:, j] *= factor[np.searchsorted(edges, values[:, j])]
        sigma = np.maximum(sigma, self.sigma_floor)
        return values, sigma

    @property
    def blind_zones(self) -> dict[str, list[tuple[float, float]]]:
        """``{joint: [(lo, hi), ...]}`` (rad; ``lo`` may be −inf, ``hi`` +inf): where the picture
        cannot tell the joint (tendon slack), as the checkpoint's slack calibration says
        (``i2j train --slack``); a reading there is a wide posterior, not a measurement. Empty
        for a model trained without slack zones."""
        return {self.joints[k]: list(reader.zones) for k, reader in self._slack}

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
