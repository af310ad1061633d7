"""The coupled map: one joint's reading corrected by a smooth function of two joints' readings.

Why: the value map (:mod:`i2j.value_map`) corrects a joint's reading as a function of that reading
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
"other_knots": [Ko] rad, "knots": [K] rad, "correction": [Ko][K] rad, "fit": {...}}``.
"""

from __future__ import annotations

import numpy as np

from i2j.errors import CheckpointError, TrainError

#: knots across the other joint's range, and knot spacing (rad) across this joint's own
DEFAULT_OTHER_KNOTS = 10
DEFAULT_SPACING = 0.25
DEFAULT_SMOOTH = 3.0
DEFAULT_MAX_ERROR = 0.3
#: usable labelled frames a fit needs at least (a sanity bound; the penalty fills the grid's gaps)
MIN_FRAMES = 200


def _hat(x: np.ndarray, knots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left knot index [N] and weight of the right knot [N] of each ``x`` (clamped to the knots)."""
    x = np.clip(x, knots[0], knots[-1])
    i = np.clip(np.searchsorted(knots, x) - 1, 0, len(knots) - 2)
    return i, (x - knots[i]) / (knots[i + 1] - knots[i])


def _basis(other: np.ndarray, own: np.ndarray, ko: np.ndarray, k: np.ndarray) -> np.ndarray:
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


def _penalty(no: int, n: int) -> np.ndarray:
    """``DᵀD`` of the first differences along both axes of an ``no × n`` grid."""
    idx = np.arange(no * n).reshape(no, n)
    pairs = [(a, b) for a, b in zip(idx[:, :-1].ravel(), idx[:, 1:].ravel())]
    pairs += [(a, b) for a, b in zip(idx[:-1, :].ravel(), idx[1:, :].ravel())]
    P = np.zeros((no * n, no * n))
    for a, b in pairs:
        P[a, a] += 1
        P[b, b] += 1
        P[a, b] -= 1
        P[b, a] -= 1
    return P


def fit_coupled_map(own: np.ndarray, other: np.ndarray, truth: np.ndarray, *, other_name: str,
                    other_knots: int = DEFAULT_OTHER_KNOTS, spacing: float = DEFAULT_SPACING,
                    smooth: float = DEFAULT_SMOOTH, max_error: float = DEFAULT_MAX_ERROR) -> dict:
    """Fit the correction of one joint's reading.

    Args:
        own: ``[N]`` this joint's readings as served (rad).
        other: ``[N]`` the other joint's readings as served (rad).
        truth: ``[N]`` this joint's true values (rad).
        other_name: the other joint's name (stored with the map).
        other_knots: knots spread evenly over the other joint's readings (1st to 99th percentile).
        spacing: knot spacing (rad) over this joint's readings (min to max).
        smooth: weight of the neighbour-difference penalty (larger: flatter).
        max_error: frames with ``|truth − own|`` above this (rad) are left out of the fit.

    Returns the map dict (see the module docstring), with ``fit``: frames used and left out.
    """
    own, other, truth = (np.asarray(a, dtype=np.float64).ravel() for a in (own, other, truth))
    if not (len(own) == len(other) == len(truth)):
        raise TrainError(f"coupled map: {len(own)} readings, {len(other)} readings of {other_name!r} and "
                         f"{len(truth)} labels; they must be one per frame")
    ok = np.isfinite(own) & np.isfinite(other) & np.isfinite(truth)
    keep = ok & (np.abs(truth - own) <= max_error)
    if keep.sum() < MIN_FRAMES:
        raise TrainError(f"coupled map: {int(keep.sum())} usable labelled frames (error ≤ {max_error:g} rad), "
                         f"need at least {MIN_FRAMES}: give more held-out frames (e.g. 'i2j dataset simulate --n 3000')")
    if not (other_knots >= 2 and spacing > 0 and smooth >= 0):
        raise TrainError(f"coupled map: other_knots = {other_knots} (≥ 2), spacing = {spacing} rad (> 0), "
                         f"smooth = {smooth} (≥ 0)")
    lo_o, hi_o = np.quantile(other[keep], [0.01, 0.99])
    if not hi_o > lo_o:
        raise TrainError(f"coupled map: joint {other_name!r} does not vary over the frames "
                         f"(readings {lo_o:g}..{hi_o:g} rad): a coupled map needs it across its range")
    ko = np.linspace(lo_o, hi_o, int(other_knots))
    lo, hi = float(own[keep].min()), float(own[keep].max())
    n = max(2, int(np.ceil((hi - lo) / spacing)) + 1)
    k = np.linspace(lo, hi, n)
    B = _basis(other[keep], own[keep], ko, k)
    r = truth[keep] - own[keep]
    A = B.T @ B + smooth * _penalty(len(ko), len(k)) + 1e-9 * np.eye(B.shape[1])
    c = np.linalg.solve(A, B.T @ r).reshape(len(ko), len(k))
    return {"other": str(other_name), "other_knots": [float(x) for x in ko], "knots": [float(x) for x in k],
            "correction": [[float(x) for x in row] for row in c],
            "fit": {"frames": int(keep.sum()), "left_out": int((ok & ~keep).sum()), "max_error": float(max_error),
                    "smooth": float(smooth)}}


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
    """Readings ``own [N]`` (rad) corrected by the map at (``other [N]``, ``own``)."""
    own = np.asarray(own, dtype=np.float64)
    return own + _basis(np.asarray(other, dtype=np.float64), own, ko, k) @ np.asarray(c).ravel()


# ------------------------------------------------------------------------------------------
# On a checkpoint: `i2j coupled-map`


def _pairs(spec: list[str] | None, joints: list[str]) -> list[tuple[str, str]]:
    """``["b", "a:b"]`` → ``[("b", other), ("a", "b")]``; default: each joint of a 2-joint model by the other."""
    if not spec:
        if len(joints) != 2:
            raise TrainError(f"the model reads {len(joints)} joints {joints}: name each map as --joint NAME:OTHER")
        return [(joints[0], joints[1]), (joints[1], joints[0])]
    out = []
    for s in spec:
        name, _, other = s.partition(":")
        if not other:
            if len(joints) != 2:
                raise TrainError(f"--joint {s}: the model reads {len(joints)} joints {joints}; say which other "
                                 "joint corrects it as NAME:OTHER")
            other = next(j for j in joints if j != name) if name in joints else ""
        bad = [j for j in (name, other) if j not in joints]
        if bad or name == other:
            raise TrainError(f"--joint {s}: need two different joints of the model ({joints})")
        out.append((name, other))
    return out


def coupled_map_checkpoint(model: str, ds, indices, out: str, *, pairs: list[str] | None = None,
                           truth: str = "auto", holdout: float = 0.2, progress: bool = True, **fit_kw) -> dict:
    """Fit coupled maps for a checkpoint on labelled frames ``indices`` of data set ``ds`` and write
    the checkpoint with them to ``out``. The frames must be held out from the model's training.

    The figures reported are honest: the maps are first fitted on the first ``1 − holdout`` of the
    frames and scored on the rest (RMS error of each joint before and after, rad); the maps stored
    are then fitted on all of them. A joint's existing coupled map is replaced, not stacked.
    """
    import time
    from pathlib import Path

    from i2j.checkpoint import read_checkpoint, save_checkpoint
    from i2j.evaluate import EvaluationError, predict_conditions, truth_of
    from i2j.sensor import JointSensor, resolve_model_path

    t0 = time.time()
    path = resolve_model_path(model)
    d = read_checkpoint(path)
    joints = list(d["joints"])
    todo = _pairs(pairs, joints)
    indices = list(indices)
    if truth == "auto":  # the true values where every frame has them (simulation), else the labels
        try:
            truth = "true" if np.isfinite(truth_of(ds, indices, joints, "true")).all() else "label"
        except EvaluationError:  # none at all (a real rig); a missing joint is named below
            truth = "label"
    Y = truth_of(ds, indices, joints, truth)  # names a missing joint or a bad `truth`
    if not np.isfinite(Y).all():
        raise TrainError(f"the data set {ds.root} has no {truth} values for some of the frames: use --truth label")
    # the readings as the sensor serves them, without the maps being (re)fitted
    base = dict(d, calibration={j: {k: v for k, v in (c or {}).items() if not (k == "coupled_map" and j in dict(todo))}
                                for j, c in (d.get("calibration") or {}).items()})
    sensor = JointSensor.from_checkpoint(base, fast=False)
    V = predict_conditions(sensor, ds, indices, batch=256, progress=progress)["clean"]["pred"]
    n_fit = int(round(len(V) * (1 - holdout)))
    cal = {j: dict(c or {}) for j, c in (d.get("calibration") or {}).items()}
    report = {}
    for name, other in todo:
        j, o = joints.index(name), joints.index(other)
        entry = {"other": other}
        m = None
        if 0 < holdout < 1 and len(V) - n_fit >= 20:
            try:
                m = fit_coupled_map(V[:n_fit, j], V[:n_fit, o], Y[:n_fit, j], other_name=other, **fit_kw)
            except TrainError as e:  # enough frames for the map, too few to hold some back: say so
                entry["held_out"] = None
                entry["not_scored"] = f"no held-out score: {e}"
        if m is not None:
            _, ko, kk, c = check_coupled_map(m, joints)
            e0 = V[n_fit:, j] - Y[n_fit:, j]
            e1 = apply_coupled_map(V[n_fit:, j], V[n_fit:, o], ko, kk, c) - Y[n_fit:, j]
            sharp = np.abs(e0) <= m["fit"]["max_error"]
            entry["held_out"] = {"frames": int(len(e0)), "rms_before": float(np.sqrt(np.mean(e0 ** 2))),
                                 "rms_after": float(np.sqrt(np.mean(e1 ** 2))),
                                 # the frames the map is fitted for (error ≤ max_error before it)
                                 "seen_frames": int(sharp.sum()),
                                 "mae_before_seen": float(np.mean(np.abs(e0[sharp]))) if sharp.any() else None,
                                 "mae_after_seen": float(np.mean(np.abs(e1[sharp]))) if sharp.any() else None}
        m = fit_coupled_map(V[:, j], V[:, o], Y[:, j], other_name=other, **fit_kw)
        m["fit"].update(dataset=Path(str(ds.root)).name, range=f"{indices[0]}:{indices[-1] + 1}" if indices else "", truth=truth)
        cal.setdefault(name, {})["coupled_map"] = m
        entry.update(frames=m["fit"]["frames"], left_out=m["fit"]["left_out"])
        report[name] = entry
    prov = dict(d.get("provenance") or {})
    prov["coupled_map"] = {"dataset": str(ds.root), "n": len(indices), "truth": truth,
                           "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "joints": report}
    new = {k: v for k, v in d.items() if k not in ("format", "format_version", "saved")}
    new.update(calibration=cal, provenance=prov)
    save_checkpoint(out, new)
    JointSensor.from_checkpoint(new, fast=False)  # it loads
    return {"checkpoint": str(out), "model": str(path), "frames": len(indices), "truth": truth,
            "seconds": round(time.time() - t0, 2), "joints": report}


def cli(args) -> dict:
    """``i2j coupled-map --model MODEL --data DIR --out MODEL.pt [--range START:STOP] [--joint NAME[:OTHER]]``."""
    from rig.dataset import Dataset
    from i2j.train import parse_range

    ds = Dataset(args.data)
    idx = parse_range(getattr(args, "map_range", None), len(ds), "--range") or list(range(len(ds)))
    kw = {k: getattr(args, k) for k in ("other_knots", "spacing", "smooth", "max_error") if getattr(args, k, None) is not None}
    return coupled_map_checkpoint(args.model, ds, idx, args.out, pairs=getattr(args, "joint", None),
                                  truth=getattr(args, "truth", "auto") or "auto", progress=not getattr(args, "json", False), **kw)
