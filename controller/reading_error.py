"""The sensor's own reading error at known true poses, on a simulated camera.

A simulated or hardware-in-the-loop rig's camera renders the arm at the true joint values
(``rig.sim.SimCamera.image_at``), so there the sensor's error is measurable: its reading of that
picture minus the truth, per joint, beside the σ it served.

- :func:`reading_error`: at one pose. The soak (``controller.bench_soak``) asks it where a target
  was missed: was the miss the sensor's reading there, or the stack's?
- :func:`reading_error_map`: over a grid of the joints' ranges: the share of the grid where the
  sensor reads a joint with |error| > ``tol``, how much of that its 2σ covers, split by where
  the camera sees the joint and its blind zones (``JointSensor.blind_zones``).
"""

from __future__ import annotations

import itertools
import math
from typing import Mapping

import numpy as np

from controller.blind import zone_holding


def in_blind_zone(sensor, joint: str, q: float) -> bool:
    """Whether ``q`` (rad) lies in one of the sensor's blind zones of ``joint``."""
    return zone_holding(getattr(sensor, "blind_zones", None), joint, q) is not None


def _read(sensor, camera, poses: list[dict[str, float]]) -> tuple[np.ndarray, np.ndarray]:
    """The sensor's values and σ ``[N, J]`` (rad, ``sensor.joints`` order) of the camera's pictures at ``poses``."""
    return sensor.predict([camera.image_at(q) for q in poses])


def reading_error(sensor, camera, truth: Mapping[str, float]) -> dict[str, dict[str, float]]:
    """``{joint: {"error": reading − truth, "sigma": σ}}`` (rad) of ``sensor`` (a ``JointSensor``)
    on the picture ``camera`` (a ``SimCamera``, or one wrapping it) takes at the true pose ``truth``,
    for the sensor's joints in ``truth``."""
    v, s = _read(sensor, camera, [dict(truth)])
    return {j: {"error": float(v[0, k] - truth[j]), "sigma": float(s[0, k])}
            for k, j in enumerate(sensor.joints) if j in truth}


def _shares(err: np.ndarray, sigma: np.ndarray, tol: float) -> dict:
    """Figures of one joint's errors and σ over a set of grid points (rad)."""
    if len(err) == 0:
        return {"points": 0}
    big = np.abs(err) > tol
    covered = np.abs(err) <= 2.0 * sigma
    return {"points": int(len(err)), "share_over_tol": float(big.mean()),
            "share_covered_2sigma": float(covered.mean()),
            "over_tol_covered_2sigma": float(covered[big].mean()) if big.any() else math.nan,
            "max_abs_error": float(np.abs(err).max()), "median_sigma": float(np.median(sigma))}


def reading_error_map(sensor, camera, grid: Mapping[str, np.ndarray], tol: float = 0.05, batch: int = 64) -> dict:
    """The sensor's reading error over the product grid ``{joint: values (rad)}`` (every
    combination), per joint: ``all``, ``seen`` and ``blind`` (the joint's own value in one of
    its blind zones) figures (:func:`_shares`), and the grid points of the errors (``errors``:
    ``{joint: [N]}``, ``poses``: ``[N, J]`` in ``grid``'s order)."""
    names = list(grid)
    poses = [dict(zip(names, map(float, p))) for p in itertools.product(*(grid[n] for n in names))]
    vals, sigs = [], []
    for i in range(0, len(poses), batch):
        v, s = _read(sensor, camera, poses[i:i + batch])
        vals.append(v)
        sigs.append(s)
    v, s = np.concatenate(vals), np.concatenate(sigs)
    P = np.array([[p[n] for n in names] for p in poses])
    out = {"tol": tol, "points": len(poses), "grid": {n: [float(grid[n][0]), float(grid[n][-1]), len(grid[n])]
                                                      for n in names}, "joints": {}, "errors": {}, "poses": P}
    for k, j in enumerate(sensor.joints):
        if j not in names:
            continue
        q = P[:, names.index(j)]
        err, sg = v[:, k] - q, s[:, k]
        blind = np.array([in_blind_zone(sensor, j, x) for x in q], dtype=bool)
        out["joints"][j] = {"all": _shares(err, sg, tol), "seen": _shares(err[~blind], sg[~blind], tol),
                            "blind": _shares(err[blind], sg[blind], tol)}
        out["errors"][j] = err
    return out
