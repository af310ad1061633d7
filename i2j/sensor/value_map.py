"""The value map: a monotone correction of a network's reading, fitted on held-out frames
(the fit: :mod:`i2j.learn.value_map_fit`; here: checking and applying it).

A regression network trained with MSE reads a joint *compressed*: towards the middle of its
range near the range's ends, and smeared near a zone the image cannot resolve (tendon slack),
where the best it can do is that zone's mean and the jump to it is learnt as a slope. The error
is systematic — the same pose, the same error — so more frames do not average it away, and a
sensorless calibration would put it into the servo's gain. Measured on the simulated rig (a
144×96 ``fast`` model, 400 frames of another seed): joint b read with a gain of about 0.93 over
[−3.4, −0.6] rad, MAE 0.119 rad outside the slack; through a value map fitted on 300 held-out
frames, 0.059 (pixel nearest neighbours: 0.047).

The map is the isotonic (non-decreasing) regression of the true value on the predicted one
(pool-adjacent-violators), summarised by ``knots`` equal-count knots and interpolated linearly
between them; beyond the outer knots it continues with slope 1 (a reading past the held-out
frames' range is shifted, not clamped). It needs held-out frames with true labels: a validation
set, not the frames the network was trained on (those it fits too well to show the compression).
"""

from __future__ import annotations

import numpy as np

from i2j.errors import CheckpointError

def check_value_map(vmap: dict, what: str = "value_map") -> tuple[np.ndarray, np.ndarray]:
    """The map's knots as arrays, or :class:`CheckpointError` for a malformed one."""
    try:
        x, y = np.asarray(vmap["x"], float), np.asarray(vmap["y"], float)
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(f"{what} is not {{'x': [...], 'y': [...]}}: the file is damaged or not from 'i2j train'") from None
    if (x.ndim != 1 or x.shape != y.shape or x.size < 2 or not (np.isfinite(x).all() and np.isfinite(y).all())
            or np.any(np.diff(x) <= 0) or np.any(np.diff(y) < 0)):
        raise CheckpointError(f"{what} is malformed ({x.size} knots; need ≥ 2 finite knots, x increasing, "
                              "y non-decreasing): the file is damaged or not from 'i2j train'")
    return x, y


def apply_value_map(values: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Readings [N] (rad) through the knots ``x``, ``y``: linear between, slope 1 beyond."""
    v = np.asarray(values, float)
    out = np.interp(v, x, y)
    lo, hi = v < x[0], v > x[-1]
    out[lo] = y[0] + (v[lo] - x[0])
    out[hi] = y[-1] + (v[hi] - x[-1])
    return out
