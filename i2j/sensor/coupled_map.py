"""The coupled map: one joint's reading corrected by a smooth function of two joints' readings.

Why: the value map (:mod:`i2j.sensor.value_map`) corrects a joint's reading as a function of that reading
alone. Where two joints share the picture, the network's error on one depends on the other too:
on the simulated rig, joint b near the top of its range reads 0.05–0.17 rad *high* with joint a
around 10.5 rad and 0.05–0.09 rad *low* with a below 9.8 rad (400 frames of seed 11, shipped sim
model) — a systematic error, the same pose giving the same error, which a 1-D map averages to
nothing and no number of frames averages away. In the closed loop it is the error the feedback
drives to: the joint is placed off by it.

The map is a tensor-product linear spline (bilinear between knots) of the correction ``truth −
reading`` over (the other joint's reading, this joint's reading), fitted by least squares with a
penalty on the differences between neighbouring knots (``smooth``), which fills and flattens the
grid where frames are few. It is fitted on held-out labelled frames — never on the frames the
network was trained on, whose errors it fits too well to show — as the sensor serves them (value
map and slack inversion applied). Frames whose error exceeds ``max_error`` are left out: there the
picture cannot tell the joint (tendon slack), the error is not a function of the reading, and the
penalty keeps the correction near its neighbours. Beyond the outer knots the correction holds its
edge value.

Stored per joint in a checkpoint's ``calibration[joint]["coupled_map"]``: ``{"other": joint name,
"other_knots": [Ko] rad, "knots": [K] rad, "correction": [Ko][K] rad, "fit": {...}}``. Here: checked and applied; the fit is in
:mod:`i2j.learn.coupled_map_fit`.
"""

from __future__ import annotations

import numpy as np

from i2j.errors import CheckpointError

def _hat(x: np.ndarray, knots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left knot index [N] and weight of the right knot [N] of each ``x`` (clamped to the knots)."""
    x = np.minimum(np.maximum(x, knots[0]), knots[-1])  # np.clip's dispatch is most of the cost at N = 1
    i = np.minimum(np.maximum(np.searchsorted(knots, x) - 1, 0), len(knots) - 2)
    return i, (x - knots[i]) / (knots[i + 1] - knots[i])


def basis(other: np.ndarray, own: np.ndarray, ko: np.ndarray, k: np.ndarray) -> np.ndarray:
    """The bilinear basis ``[N, Ko·K]`` (row-major in (other knot, own knot))."""
    n = len(own)
    io, wo = _hat(other, ko)
    i, w = _hat(own, k)
    B = np.zeros((n, len(ko), len(k)))
    rows = np.arange(n)
    B[rows, io, i] = (1 - wo) * (1 - w)
    B[rows, io + 1, i] = wo * (1 - w)
    B[rows, io, i + 1] = (1 - wo) * w
    B[rows, io + 1, i + 1] = wo * w
    return B.reshape(n, -1)


def check_coupled_map(cmap: dict, joints: list[str], what: str = "coupled_map") -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """``(other joint column, other knots [Ko], knots [K], correction [Ko, K])`` of a stored map;
    ``CheckpointError`` naming ``what`` when it is malformed or names a joint the model lacks."""
    try:
        other = cmap["other"]
        ko = np.asarray(cmap["other_knots"], dtype=np.float64)
        k = np.asarray(cmap["knots"], dtype=np.float64)
        c = np.asarray(cmap["correction"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{what} is malformed ({e}): the file is damaged or not from 'i2j coupled-map'") from e
    if other not in joints:
        raise CheckpointError(f"{what} corrects by joint {other!r}, which the model does not read ({joints})")
    good = (ko.ndim == 1 and k.ndim == 1 and len(ko) >= 2 and len(k) >= 2 and c.shape == (len(ko), len(k))
            and np.all(np.diff(ko) > 0) and np.all(np.diff(k) > 0) and np.all(np.isfinite(c)))
    if not good:
        raise CheckpointError(f"{what} is malformed (knots {ko.shape} and {k.shape}, increasing; correction "
                              f"{c.shape}, finite): the file is damaged or not from 'i2j coupled-map'")
    return joints.index(other), ko, k, c


def apply_coupled_map(own: np.ndarray, other: np.ndarray, ko: np.ndarray, k: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Readings ``own [N]`` (rad) corrected by the map at (``other [N]``, ``own``): the
    :func:`basis` row times ``c``, computed from its four non-zero weights (the sensor runs this
    on every frame; building the dense basis cost ~8× as much at N = 1)."""
    own = np.asarray(own, dtype=np.float64)
    io, wo = _hat(np.asarray(other, dtype=np.float64), ko)
    i, w = _hat(own, k)
    c = np.asarray(c, dtype=np.float64)
    return own + ((1 - wo) * ((1 - w) * c[io, i] + w * c[io, i + 1])
                  + wo * ((1 - w) * c[io + 1, i] + w * c[io + 1, i + 1]))
