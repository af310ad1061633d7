"""Session adaptation: a few labelled frames of today's rig correct yesterday's model.

A tendon-driven joint is pulled by two tendons, one per side of its straight pose, and each
settles and stretches on its own: today's rig reads each side of the range shifted by its own
offset (and a slack zone between them that grew or shrank). So by default (``correction
"sides"``) adaptation fits, per joint, **two offsets**, one for the readings below a split and
one above it, the split being the gap between two neighbouring adaptation readings that fits
the frames best (medians, shrunk towards 0 by a weak prior; at least ``min_side`` frames a
side). It is stored as a two-knot value map (``i2j.sensor.value_map``: linear across the gap, the
offsets beyond), so it is global on each side and cannot forget the parts of the range the new
frames miss. On the real photographs, after each of seven session starts from 20 frames, this
read the next 40–80 photographs better than one line per joint every time (MAE 0.265 rad on
average against 0.356, and 0.348 with the fine-tune that was the default before; docs/sensor.md).

``correction "line"`` refits instead one affine map ``true ≈ a + k·predicted`` per joint (least
squares with a weak prior that pulls k to 1 and a to 0, so 5 frames are enough and 50 are
better): the right model for a pure change of gain (DESIGN.md: k 0.9–1.26 between sessions).

Optionally, before the correction, a short fine-tune of every weight (``full_steps``, mild
jitter, batch norm frozen, weights pulled to their old values), and after it a few steps on the
head alone (``head_steps``). σ is recalibrated on the leave-one-out residuals of the new frames.

Seconds on a CPU: the network runs once per frame; the fits are closed-form.
"""

from __future__ import annotations

import copy
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from i2j.errors import TrainError
from i2j.learn.data import index_ranges, load_inputs
from i2j.learn.drift import apply_sides, fit_affine, fit_offset, fit_sides, loo_affine_residuals, loo_sides_residuals
from i2j.learn.sigma_fit import cover_scale
from i2j.learn.train import jitter, predict_arrays
from i2j.sensor import resolve_model_path
from i2j.sensor.checkpoint import load_checkpoint, save_checkpoint
from i2j.sensor.models import JointNet
from i2j.sensor.preprocess import Preprocess
from i2j.sensor.value_map import apply_value_map, check_value_map


@dataclass
class AdaptConfig:
    """Attributes:
        prior: strength of the pull of gain to 1 and offset to 0, in equivalent frames.
        head_steps: fine-tune steps of the head after the affine fit (0: affine only).
        head_lr: learning rate of that fine-tune.
        anchor: weight of the pull of the head's weights to their old values.
        cover: share of leave-one-out errors that 2σ should hold after adaptation.
        full_steps: steps of a fine-tune of *every* weight on the new frames (with mild
            photometric jitter, batch norm statistics frozen, weights pulled to their old values),
            run before the affine fit (0: off).
        full_lr, full_anchor: its learning rate and pull strength.
        correction: ``"sides"`` (an offset each side of a split, the default) or ``"line"``
            (gain and offset); see the module docstring.
        min_side: adaptation frames each side of the split needs at least (``"sides"``).
    """

    prior: float = 0.5
    head_steps: int = 0
    head_lr: float = 1e-3
    anchor: float = 1.0
    cover: float = 0.94
    seed: int = 0
    full_steps: int = 0
    full_lr: float = 5e-4
    full_anchor: float = 1e-2
    correction: str = "sides"
    min_side: int = 3


#: the corrections :class:`AdaptConfig` knows
CORRECTIONS = ("sides", "line")


def _finetune_all(model: JointNet, pre: Preprocess, X: np.ndarray, Y: np.ndarray, cfg: AdaptConfig) -> None:
    """Every weight learns on the few frames, pulled towards its old value (in place)."""
    torch.manual_seed(cfg.seed)
    g = torch.Generator().manual_seed(cfg.seed)
    old = [p.detach().clone() for p in model.parameters()]
    opt = torch.optim.Adam(model.parameters(), lr=cfg.full_lr)
    Yt = torch.as_tensor(Y, dtype=torch.float32)
    sc = model.out_scale.abs().clone()
    model.train()
    for m in model.modules():  # a few frames cannot re-estimate batch statistics
        if isinstance(m, torch.nn.BatchNorm2d):
            m.eval()
    for _ in range(cfg.full_steps):
        x = pre.tensor(X)
        if pre.mean is None and pre.std is None:
            x = jitter(x, g, 0.5)
        v, _ = model(x)
        loss = (((v - Yt) / sc) ** 2).mean() + cfg.full_anchor * sum(((p - q) ** 2).sum() for p, q in zip(model.parameters(), old))
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()


def compose_value_maps(inner: dict | None, outer: dict) -> dict:
    """The value map ``outer(inner(v))`` as knots (both non-decreasing, slope 1 beyond their knots)."""
    ox, oy = np.asarray(outer["x"], float), np.asarray(outer["y"], float)
    if not inner:
        return {"x": [float(v) for v in ox], "y": [float(v) for v in oy]}
    ix, iy = np.asarray(inner["x"], float), np.asarray(inner["y"], float)
    # where inner reaches each outer knot (its flats: any point of them does)
    pre = np.where(ox < iy[0], ix[0] + (ox - iy[0]), np.where(ox > iy[-1], ix[-1] + (ox - iy[-1]), np.interp(ox, iy, ix)))
    X = np.unique(np.concatenate([ix, pre]))
    X = X[np.concatenate([[True], np.diff(X) > 1e-9])]
    Y = np.maximum.accumulate(apply_value_map(apply_value_map(X, ix, iy), ox, oy))
    return {"x": [float(v) for v in X], "y": [float(v) for v in Y]}


def adapt_model(model: JointNet, pre: Preprocess, X: np.ndarray, Y: np.ndarray,
                config: AdaptConfig | None = None, sigma_scale: Sequence[float] | None = None,
                sigma_bins: Sequence[dict | None] | None = None,
                value_maps: Sequence[dict | None] | None = None) -> tuple[JointNet, dict]:
    """Adapted copy of ``model`` from uint8 inputs ``X [N,H,W,3]`` and labels ``Y [N,J]`` (rad).

    ``sigma_bins`` (per joint, the checkpoint's ``{"edges", "factor"}`` or None): the sensor
    multiplies σ by these band factors on top of the scale, so the new scale is fitted on top of
    them too. ``value_maps`` (per joint, the checkpoint's ``value_map`` or None): the sensor's
    correction of the network's reading; ``"sides"`` fits on top of it and returns the composed
    map, ``"line"`` replaces it. Returns ``(model, info)``; ``info`` has per joint the correction
    (``gain``/``offset`` of the line, or the ``sides`` offsets and ``value_map``), the adaptation
    frames' MAE before and after, and the new ``sigma_scale``.
    """
    cfg = config or AdaptConfig()
    if cfg.correction not in CORRECTIONS:
        raise TrainError(f"unknown adaptation correction {cfg.correction!r}: use one of {', '.join(CORRECTIONS)}")
    if len(X) < 2:
        raise TrainError(f"adaptation needs at least 2 labelled frames, got {len(X)}")
    if cfg.head_steps > 0 and not hasattr(model, "head"):
        raise TrainError(f"--head-steps needs a model with one head; a {model.arch!r} model has none "
                         "(use the default fine-tune, --full-steps)")
    J = Y.shape[1]
    maps = list(value_maps) if value_maps is not None else [None] * J
    model = copy.deepcopy(model).eval()
    if cfg.full_steps > 0:
        _finetune_all(model, pre, X, Y, cfg)
    v0, _ = predict_arrays(model, pre, X)
    info: dict = {"n": int(len(X)), "correction": cfg.correction, "joints": {}}
    new_maps = _fit_corrections(model, v0, Y, maps, cfg, info["joints"])
    if cfg.head_steps > 0:
        _finetune_head(model, pre, X, Y, cfg)
    v1, s1 = predict_arrays(model, pre, X)
    scales = []
    for j in range(J):
        served = _mapped(v1[:, j], new_maps[j])
        if cfg.head_steps > 0:
            res = np.abs(Y[:, j] - served)  # in-sample after fine-tune: widened by the prior below
        elif cfg.correction == "line":
            res = np.abs(loo_affine_residuals(v0[:, j], Y[:, j], cfg.prior))
        else:
            res = np.abs(loo_sides_residuals(_mapped(v0[:, j], maps[j]), Y[:, j], 2 * cfg.prior, cfg.min_side))
        scales.append(_adapted_scale(res, s1[:, j], served, sigma_bins[j] if sigma_bins is not None else None,
                                     float(sigma_scale[j]) if sigma_scale is not None else None, cfg.cover))
        info["joints"][j].update(mae_after=float(np.abs(served - Y[:, j]).mean()), sigma_scale=scales[-1])
        if cfg.correction == "sides":
            info["joints"][j]["value_map"] = new_maps[j]
    info["sigma_scale"] = scales
    return model, info


def _mapped(v: np.ndarray, vmap: dict | None) -> np.ndarray:
    """Readings ``v`` (rad) through the value map ``vmap`` (any ``{"x", "y"}`` knots, as the sensor applies them)."""
    return apply_sides(v, vmap) if vmap else v


def _fit_corrections(model: JointNet, v0: np.ndarray, Y: np.ndarray, maps: list, cfg: AdaptConfig,
                     info: dict) -> list[dict | None]:
    """Fit each joint's correction of the readings ``v0 [N,J]`` (rad) to ``Y``: a line folded into
    ``model``'s output map, or sides on top of the old value map ``maps[j]``. Fills ``info`` per
    joint; returns the new value maps (None for a line)."""
    off = model.out_offset.numpy().astype(float).copy()
    sc = model.out_scale.numpy().astype(float).copy()
    new_maps: list[dict | None] = []
    for j in range(Y.shape[1]):
        if cfg.correction == "line":
            a, k = fit_affine(v0[:, j], Y[:, j], cfg.prior)
            off[j] = a + k * off[j]
            sc[j] = k * sc[j]
            info[j] = {"correction": "line", "gain": k, "offset": a,
                       "mae_before": float(np.abs(_mapped(v0[:, j], maps[j]) - Y[:, j]).mean())}
            new_maps.append(None)
        else:
            m0 = _mapped(v0[:, j], maps[j])
            fit = fit_sides(m0, Y[:, j], 2 * cfg.prior, cfg.min_side)
            kind = "sides" if fit else "offset (no split with enough frames a side)"
            fit = fit or fit_offset(m0, Y[:, j], 2 * cfg.prior)
            info[j] = {"correction": kind, "offset_below": fit["below"], "offset_above": fit["above"],
                       "split": fit["x"] if kind == "sides" else None,
                       "mae_before": float(np.abs(m0 - Y[:, j]).mean())}
            new_maps.append(compose_value_maps(maps[j], fit))
    if cfg.correction == "line":
        model.set_output_affine(off, sc)
    return new_maps


def _finetune_head(model: JointNet, pre: Preprocess, X: np.ndarray, Y: np.ndarray, cfg: AdaptConfig) -> None:
    """``cfg.head_steps`` Adam steps on the head alone (features fixed), anchored to its old weights."""
    torch.manual_seed(cfg.seed)
    with torch.no_grad():
        feats = model.embedding(pre.tensor(X))
    head = model.head
    old = [p.detach().clone() for p in head.parameters()]
    opt = torch.optim.Adam(head.parameters(), lr=cfg.head_lr)
    Yt = torch.as_tensor(Y, dtype=torch.float32)
    scale_t = model.out_scale.abs().detach()
    for _ in range(cfg.head_steps):
        value, log_sigma = model._output(head(feats))
        err = (value - Yt) / scale_t
        reg = sum(((p - q) ** 2).sum() for p, q in zip(head.parameters(), old))
        loss = (err ** 2).mean() + cfg.anchor * reg
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()


def _adapted_scale(res: np.ndarray, sigma: np.ndarray, served: np.ndarray, bins: dict | None,
                   old: float | None, cover: float) -> float:
    """One joint's new σ scale: 2σ holds ``cover`` of the residuals ``res`` [N] (rad) against the
    network's σ [N] (over the band factors ``bins`` at the ``served`` readings); never below the
    ``old`` scale (a few frames are weak evidence: they may widen σ, never narrow it), nor 1e-3."""
    z = res / np.maximum(sigma, 1e-9)
    if bins:
        z = z / np.asarray(bins["factor"], float)[np.searchsorted(np.asarray(bins["edges"], float), served)]
    s_new = cover_scale(z, cover)
    return s_new if old is None else max(s_new, old)


def _adapted_calibration(cal: dict, info: dict, joints: list[str], cfg: AdaptConfig, n: int,
                         prov: dict) -> tuple[dict, dict]:
    """The checkpoint's calibration ``cal`` with :func:`adapt_model`'s ``info`` in it (the new σ
    scale; with sides the composed value map, with a line the old map dropped, a warning in
    ``prov`` saying so) → ``(calibration, the per-joint info for the provenance)``."""
    jinfo = {}
    for k, j in enumerate(joints):
        ji = info["joints"][k]
        cal[j] = dict(cal.get(j) or {}, sigma_scale=ji["sigma_scale"], on=f"adaptation ({n} frames, leave-one-out)")
        if cfg.correction == "sides":
            cal[j]["value_map"] = ji["value_map"]  # the old map with the sides on top
        elif cal[j].pop("value_map", None) is not None:
            # the map corrected the old network's reading; the adapted line is fitted on the
            # network's own output and replaces it (a map on top would correct twice)
            msg = f"joint {j}: the value map of the model was dropped; the adaptation's line replaces it"
            warnings.warn(msg, stacklevel=3)
            prov["warnings"] = list(prov.get("warnings") or []) + [msg]
        jinfo[j] = {kk: v for kk, v in ji.items() if kk != "value_map"}
    return cal, jinfo


def _drop_coupled_maps(cal: dict, prov: dict) -> dict:
    """``cal`` without its coupled maps (a warning in ``prov`` names the joints): a coupled map
    (i2j coupled-map) was fitted on the readings before this adaptation, of both joints it
    couples, and on today's readings it would correct the wrong error."""
    dropped = [j for j, c in cal.items() if isinstance(c, dict) and c.get("coupled_map")]
    if not dropped:
        return cal
    cal = {j: ({k: v for k, v in c.items() if k != "coupled_map"} if isinstance(c, dict) else c) for j, c in cal.items()}
    msg = (f"joint(s) {', '.join(dropped)}: the coupled map was dropped (fitted on the readings before the "
           "adaptation); fit it again with 'i2j coupled-map' on held-out frames of today's rig")
    warnings.warn(msg, stacklevel=3)
    prov["warnings"] = list(prov.get("warnings") or []) + [msg]
    return cal


def adapt_checkpoint(model_name: str, ds, indices: Sequence[int], out, config: AdaptConfig | None = None) -> dict:
    """Adapt a checkpoint (path or shipped name) on samples ``indices`` of ``ds``; write ``out``.

    The new checkpoint keeps the old one's everything, with new weights/affine, a new
    calibration, and one more entry in ``provenance["adapted_on"]``.
    """
    t0 = time.time()
    path = resolve_model_path(model_name)
    model, d = load_checkpoint(path)
    joints = list(d["joints"])
    missing = [j for j in joints if j not in ds.joints]
    if missing:
        raise TrainError(f"the data set {ds.root} has no labels for joint(s) {missing} of the model "
                         f"(it has {ds.joints}): adapt on frames labelled with the model's joints")
    slack = [j for j in joints if ((d.get("calibration") or {}).get(j) or {}).get("slack")]
    if slack:
        raise TrainError(f"{path} reads joint(s) {slack} through slack zones (trained with --slack): its network "
                         "outputs the visible coordinate, which an adaptation's line on the joint would mix up; "
                         "retrain with 'i2j train --slack ...' on today's frames instead")
    indices = list(indices)
    if len(indices) < 2:
        raise TrainError(f"adaptation needs at least 2 labelled frames; the range holds {len(indices)}")
    pre = Preprocess.from_dict(d["preprocess"])
    cols = [list(ds.joints).index(j) for j in joints]
    Y = ds.labels()[indices][:, cols]
    X = load_inputs(ds, indices, pre)
    old_scale = [float((d.get("calibration") or {}).get(j, {}).get("sigma_scale", 1.0)) for j in joints]
    old_bins = [((d.get("calibration") or {}).get(j) or {}).get("sigma_bins") for j in joints]
    old_maps = [((d.get("calibration") or {}).get(j) or {}).get("value_map") for j in joints]
    for j, vm in zip(joints, old_maps):
        if vm:
            check_value_map(vm, f"{path}: joint {j}'s value_map")
    cfg = config or AdaptConfig()
    new_model, info = adapt_model(model, pre, X, Y, cfg, sigma_scale=old_scale, sigma_bins=old_bins, value_maps=old_maps)
    prov = dict(d.get("provenance") or {})
    cal, jinfo = _adapted_calibration(dict(d.get("calibration") or {}), info, joints, cfg, len(indices), prov)
    cal = _drop_coupled_maps(cal, prov)
    prov["adapted_on"] = list(prov.get("adapted_on") or []) + [{
        "dataset": str(ds.root), "dataset_name": Path(str(ds.root)).name, "range": index_ranges(indices),
        "n": len(indices), "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": dict(vars(cfg)), "joints": jinfo}]
    new = {k: v for k, v in d.items() if k not in ("format", "format_version", "saved", "train_state")}
    new.update(state_dict={k: v.detach().clone() for k, v in new_model.state_dict().items()},
               calibration=cal, provenance=prov)
    save_checkpoint(out, new)
    return {"checkpoint": str(out), "model": str(path), "n": len(indices), "range": index_ranges(indices),
            "seconds": round(time.time() - t0, 2), "joints": jinfo}
