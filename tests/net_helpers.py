"""Small synthetic data sets for the network's tests: a bar whose position and tilt encode q."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rig.dataset import DatasetWriter


def bar_image(qa: float, qb: float, w: int = 64, h: int = 48, seed: int = 0) -> np.ndarray:
    """A dark frame with a bright line: its x position follows ``qa``, its tilt ``qb`` (rad, ±1)."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 30, (h, w, 3), dtype=np.uint8)
    cx = int((0.5 + 0.35 * qa) * w)
    dx = int(0.3 * qb * h)
    cv2.line(img, (cx - dx, 0), (cx + dx, h - 1), (255, 255, 255), max(1, w // 16))
    return img


def make_bar_dataset(root: Path, n: int = 32, seed: int = 0, gain: float = 1.0, offset: float = 0.0,
                     w: int = 64, h: int = 48, drift: float = 0.0,
                     sides: tuple[float, float, float] | None = None) -> Path:
    """``n`` samples with q drawn in [-1, 1]; labels are ``offset + g * q`` (a drifted rig), the
    gain ``g`` growing from ``gain`` to ``gain * (1 + drift)`` over the samples (a rig that drifts).
    ``sides = (split, below, above)``: each label also moves by ``below`` where q < split and by
    ``above`` elsewhere (each tendon of a joint stretched on its own)."""
    rng = np.random.default_rng(seed)
    with DatasetWriter(root, ["a", "b"], {"rig": "synthetic bars"}, fsync=False) as wr:
        for i in range(n):
            qa, qb = rng.uniform(-1, 1, 2)
            g = gain * (1 + drift * i / max(1, n - 1))
            lab = {"a": offset + g * qa, "b": offset + g * qb}
            if sides is not None:
                lab = {k: v + (sides[1] if q < sides[0] else sides[2]) for (k, v), q in zip(lab.items(), (qa, qb))}
            wr.append(bar_image(qa, qb, w, h, seed * 1000 + i), lab, t=i * 0.1)
    return root
