"""The coupled map's fit (:mod:`i2j.sensor.coupled_map` says what the map is and applies it):
penalised least squares on held-out labelled frames as the sensor serves them, and the
checkpoint-level step behind ``i2j coupled-map``."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from i2j.errors import EvaluationError, TrainError
from i2j.learn.data import predict_conditions, truth_of
from i2j.sensor import JointSensor, resolve_model_path
from i2j.sensor.checkpoint import read_checkpoint, save_checkpoint
from i2j.sensor.coupled_map import apply_coupled_map, basis, check_coupled_map

#: knots across the other joint's range, and knot spacing (rad) across this joint's own
DEFAULT_OTHER_KNOTS = 10
DEFAULT_SPACING = 0.25
DEFAULT_SMOOTH = 3.0
DEFAULT_MAX_ERROR = 0.3
#: usable labelled frames a fit needs at least (a sanity bound; the penalty fills the grid's gaps)
MIN_FRAMES = 200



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
    B = basis(other[keep], own[keep], ko, k)
    r = truth[keep] - own[keep]
    A = B.T @ B + smooth * _penalty(len(ko), len(k)) + 1e-9 * np.eye(B.shape[1])
    c = np.linalg.solve(A, B.T @ r).reshape(len(ko), len(k))
    return {"other": str(other_name), "other_knots": [float(x) for x in ko], "knots": [float(x) for x in k],
            "correction": [[float(x) for x in row] for row in c],
            "fit": {"frames": int(keep.sum()), "left_out": int((ok & ~keep).sum()), "max_error": float(max_error),
                    "smooth": float(smooth)}}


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


def _truth(ds, indices: list[int], joints: list[str], truth: str) -> tuple[str, np.ndarray]:
    """``(truth, Y)``: which values the maps are fitted to (``"auto"``: the true values where every
    frame has them, i.e. simulation, else the labels) and those values [N,J] (rad)."""
    if truth == "auto":
        try:
            truth = "true" if np.isfinite(truth_of(ds, indices, joints, "true")).all() else "label"
        except EvaluationError:  # none at all (a real rig); a missing joint is named below
            truth = "label"
    Y = truth_of(ds, indices, joints, truth)  # names a missing joint or a bad `truth`
    if not np.isfinite(Y).all():
        raise TrainError(f"the data set {ds.root} has no {truth} values for some of the frames: use --truth label")
    return truth, Y


def _held_out_score(V: np.ndarray, Y: np.ndarray, j: int, o: int, n_fit: int, other: str, joints: list[str],
                    fit_kw: dict) -> dict:
    """Joint ``j``'s map (corrected by joint ``o``) fitted on the first ``n_fit`` readings ``V``
    [N,J] and scored on the rest against ``Y`` (rad) → ``{"held_out": …}`` (or, with too few
    frames to hold some back, ``held_out`` None and ``not_scored`` saying why)."""
    try:
        m = fit_coupled_map(V[:n_fit, j], V[:n_fit, o], Y[:n_fit, j], other_name=other, **fit_kw)
    except TrainError as e:  # enough frames for the map, too few to hold some back: say so
        return {"held_out": None, "not_scored": f"no held-out score: {e}"}
    _, ko, kk, c = check_coupled_map(m, joints)
    e0 = V[n_fit:, j] - Y[n_fit:, j]
    e1 = apply_coupled_map(V[n_fit:, j], V[n_fit:, o], ko, kk, c) - Y[n_fit:, j]
    sharp = np.abs(e0) <= m["fit"]["max_error"]
    return {"held_out": {"frames": int(len(e0)), "rms_before": float(np.sqrt(np.mean(e0 ** 2))),
                         "rms_after": float(np.sqrt(np.mean(e1 ** 2))),
                         # the frames the map is fitted for (error ≤ max_error before it)
                         "seen_frames": int(sharp.sum()),
                         "mae_before_seen": float(np.mean(np.abs(e0[sharp]))) if sharp.any() else None,
                         "mae_after_seen": float(np.mean(np.abs(e1[sharp]))) if sharp.any() else None}}


def coupled_map_checkpoint(model: str, ds, indices, out: str, *, pairs: list[str] | None = None,
                           truth: str = "auto", holdout: float = 0.2, progress: bool = True, **fit_kw) -> dict:
    """Fit coupled maps for a checkpoint on labelled frames ``indices`` of data set ``ds`` and write
    the checkpoint with them to ``out``. The frames must be held out from the model's training.

    The figures reported are honest: the maps are first fitted on the first ``1 − holdout`` of the
    frames and scored on the rest (RMS error of each joint before and after, rad); the maps stored
    are then fitted on all of them. A joint's existing coupled map is replaced, not stacked.
    """

    t0 = time.time()
    path = resolve_model_path(model)
    d = read_checkpoint(path)
    joints = list(d["joints"])
    todo = _pairs(pairs, joints)
    indices = list(indices)
    truth, Y = _truth(ds, indices, joints, truth)
    # the readings as the sensor serves them, without the maps being (re)fitted
    base = dict(d, calibration={j: {k: v for k, v in (c or {}).items() if not (k == "coupled_map" and j in dict(todo))}
                                for j, c in (d.get("calibration") or {}).items()})
    sensor = JointSensor.from_checkpoint(base)
    V = predict_conditions(sensor, ds, indices, batch=256, progress=progress)["clean"]["pred"]
    n_fit = int(round(len(V) * (1 - holdout)))
    cal = {j: dict(c or {}) for j, c in (d.get("calibration") or {}).items()}
    report = {}
    for name, other in todo:
        j, o = joints.index(name), joints.index(other)
        entry = {"other": other}
        if 0 < holdout < 1 and len(V) - n_fit >= 20:
            entry.update(_held_out_score(V, Y, j, o, n_fit, other, joints, fit_kw))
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
    JointSensor.from_checkpoint(new)  # it loads
    return {"checkpoint": str(out), "model": str(path), "frames": len(indices), "truth": truth,
            "seconds": round(time.time() - t0, 2), "joints": report}
