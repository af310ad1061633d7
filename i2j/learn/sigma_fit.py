"""σ's calibration fit: one scale per joint (and optionally a factor per band of the predicted
value) so that 2σ holds a chosen share of held-out errors. The sensor applies the result
(:class:`i2j.sensor.readout.ReadOut`). :func:`cover_scale` is the rule itself, which every σ fit
uses (this calibration, adaptation, the recipe's forward errors, the nearest-neighbour reader)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

#: Validation samples per band of the predicted value that a band's σ factor needs (see calibrate).
SIGMA_BIN_MIN = 30
#: The smallest σ scale a fit gives (a factor on σ).
SCALE_MIN = 1e-3


def cover_scale(z: np.ndarray, cover: float, axis: int | None = None):
    """The factor on σ that makes 2σ hold ``cover`` of the errors: half the ``cover`` quantile of
    ``z`` = |error| / σ (unitless), never below :data:`SCALE_MIN`. ``axis`` None: one float over
    all of ``z``; else an array, one factor per slice (e.g. ``axis=0`` on ``[N, J]``: ``[J]``)."""
    s = np.maximum(np.quantile(z, cover, axis=axis) / 2.0, SCALE_MIN)
    return float(s) if axis is None else s


def calibrate(values: np.ndarray, sigmas: np.ndarray, truth: np.ndarray, joints: Sequence[str],
              cover: float = 0.94, on: str = "validation", bins: int = 0) -> dict:
    """One σ scale per joint so that ``cover`` of held-out errors lie inside 2σ.

    ``bins`` > 0 (and at least ``SIGMA_BIN_MIN`` samples a band): also ``sigma_bins`` — inner edges
    of ``bins`` equal-count bands of the predicted value (rad) and a factor per band on top of the
    scale, fitted the same way inside each band (:class:`i2j.sensor.readout.ReadOut` applies them).

    Returns ``{joint: {"sigma_scale", "mae", "cover_1s", "cover_2s", "n", "on"}}`` (coverages
    after scaling, on the same residuals: an in-sample figure; report coverage on other data).
    """
    out = {}
    for j, name in enumerate(joints):
        err = np.abs(truth[:, j] - values[:, j])
        z = err / np.maximum(sigmas[:, j], 1e-9)
        s = cover_scale(z, cover) if len(z) else 1.0
        out[name] = {"sigma_scale": s, "mae": float(err.mean()) if len(err) else float("nan"),
                     "n": int(len(z)), "on": on}
        zs = z / s
        if bins and len(z) >= bins * SIGMA_BIN_MIN:
            # one more factor per band of the *predicted* value (equal counts): where the picture
            # cannot tell the joint (tendon slack) the reading sits in a few bands with large
            # errors; a single scale would be too small there and too large everywhere else
            edges = np.quantile(values[:, j], np.linspace(0, 1, bins + 1))[1:-1]
            k = np.searchsorted(edges, values[:, j])
            f = np.array([cover_scale(zs[k == b], cover) if np.any(k == b) else 1.0 for b in range(bins)])
            out[name]["sigma_bins"] = {"edges": [float(e) for e in edges], "factor": [float(x) for x in f]}
            zs = zs / f[k]
        out[name].update(cover_1s=float(np.mean(zs <= 1)) if len(z) else float("nan"),
                         cover_2s=float(np.mean(zs <= 2)) if len(z) else float("nan"))
    return out
