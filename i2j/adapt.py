"""Session adaptation: a few labelled frames of today's rig correct yesterday's model.

The real rig's image→joint map drifts mostly by a change of gain (DESIGN.md: true ≈ k·predicted,
k 0.9–1.26 between sessions), so adaptation first refits, per joint, an affine map
``true ≈ a + k·predicted`` on the new frames (least squares with a weak prior that pulls k to 1
and a to 0, so 5 frames are enough and 50 are better). Being one global line per joint it
cannot forget parts of the range the new frames miss. Then, optionally, a short fine-tune of the
head (a few dozen steps, weights pulled towards their old values) takes up what a line cannot.
σ is recalibrated on the leave-one-out residuals of the new frames.

Seconds on a CPU: the convolutions run once per frame; only the head learns.
"""

from __future__ import annotations

import argparse
import copy
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from i2j.errors import TrainError
from i2j.models import JointNet
from i2j.preprocess import Preprocess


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
    """

    prior: float = 0.5
    head_steps: int = 0
    head_lr: float = 1e-3
    anchor: float = 1.0
    cover: float = 0.94
    seed: int = 0
    full_steps: int = 40
    full_lr: float = 5e-4
    full_anchor: float = 1e-2


def fit_affine(pred: np.ndarray, truth: np.ndarray, prior: float = 2.0) -> tuple[float, float]:
    """``(a, k)`` minimising Σ(truth − a − k·pred)² + prior·(n_scale²·(k−1)² + a²) for one joint.

    The prior is scaled by the spread of ``pred`` so it counts like ``prior`` frames.
    """
    pred = np.asarray(pred, float)
    truth = np.asarray(truth, float)
    var = max(float(np.mean(pred ** 2)), 1e-6)
    A = np.stack([np.ones_like(pred), pred], 1)
    lam = np.diag([prior, prior * var])
    rhs = A.T @ truth + lam @ np.array([0.0, 1.0])
    a, k = np.linalg.solve(A.T @ A + lam, rhs)
    return float(a), float(k)


def loo_affine_residuals(pred: np.ndarray, truth: np.ndarray, prior: float) -> np.ndarray:
    """Leave-one-out residuals of :func:`fit_affine` (what a new frame's error looks like)."""
    n = len(pred)
    out = np.empty(n)
    for i in range(n):
        m = np.arange(n) != i
        a, k = fit_affine(pred[m], truth[m], prior)
        out[i] = truth[i] - (a + k * pred[i])
    return out


def _finetune_all(model: JointNet, pre: Preprocess, X: np.ndarray, Y: np.ndarray, cfg: AdaptConfig) -> None:
    """Every weight learns on the few frames, pulled towards its old value (in place)."""
    from i2j.train import _jitter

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
            x = _jitter(x, g, 0.5)
        v, _ = model(x)
        loss = (((v - Yt) / sc) ** 2).mean() + cfg.full_anchor * sum(((p - q) ** 2).sum() for p, q in zip(model.parameters(), old))
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()


def adapt_model(model: JointNet, pre: Preprocess, X: np.ndarray, Y: np.ndarray,
                config: AdaptConfig | None = None, sigma_scale: Sequence[float] | None = None,
                sigma_bins: Sequence[dict | None] | None = None) -> tuple[JointNet, dict]:
    """Adapted copy of ``model`` from uint8 inputs ``X [N,H,W,3]`` and labels ``Y [N,J]`` (rad).

    ``sigma_bins`` (per joint, the checkpoint's ``{"edges", "factor"}`` or None): the sensor
    multiplies σ by these band factors on top of the scale, so the new scale is fitted on top of
    them too. Returns ``(model, info)``; ``info`` has per joint the fitted ``gain``/``offset``, the
    adaptation frames' MAE before and after, and the new ``sigma_scale``.
    """
    from i2j.train import predict_arrays

    cfg = config or AdaptConfig()
    if len(X) < 2:
        raise TrainError(f"adaptation needs at least 2 labelled frames, got {len(X)}")
    if cfg.head_steps > 0 and not hasattr(model, "head"):
        raise TrainError(f"--head-steps needs a model with one head; a {model.arch!r} model has none "
                         "(use the default fine-tune, --full-steps)")
    model = copy.deepcopy(model).eval()
    if cfg.full_steps > 0:
        _finetune_all(model, pre, X, Y, cfg)
    v0, s0 = predict_arrays(model, pre, X)
    J = Y.shape[1]
    info: dict = {"n": int(len(X)), "joints": {}}
    off = model.out_offset.numpy().astype(float).copy()
    sc = model.out_scale.numpy().astype(float).copy()
    for j in range(J):
        a, k = fit_affine(v0[:, j], Y[:, j], cfg.prior)
        off[j] = a + k * off[j]
        sc[j] = k * sc[j]
        info["joints"][j] = {"gain": k, "offset": a, "mae_before": float(np.abs(v0[:, j] - Y[:, j]).mean())}
    model.set_output_affine(off, sc)

    if cfg.head_steps > 0:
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

    v1, s1 = predict_arrays(model, pre, X)
    scales = []
    for j in range(J):
        if cfg.head_steps > 0:
            res = np.abs(Y[:, j] - v1[:, j])  # in-sample after fine-tune: widened by the prior below
        else:
            res = np.abs(loo_affine_residuals(v0[:, j], Y[:, j], cfg.prior))
        z = res / np.maximum(s1[:, j], 1e-9)
        bins = sigma_bins[j] if sigma_bins is not None else None
        if bins:
            z = z / np.asarray(bins["factor"], float)[np.searchsorted(np.asarray(bins["edges"], float), v1[:, j])]
        s_new = float(np.quantile(z, cfg.cover) / 2.0)
        if sigma_scale is not None:  # a few frames are weak evidence: they may widen σ, never narrow it
            s_new = max(s_new, float(sigma_scale[j]))
        scales.append(max(s_new, 1e-3))
        info["joints"][j].update(mae_after=float(np.abs(v1[:, j] - Y[:, j]).mean()), sigma_scale=scales[-1])
    info["sigma_scale"] = scales
    return model, info


def adapt_checkpoint(model_name: str, ds, indices: Sequence[int], out, config: AdaptConfig | None = None) -> dict:
    """Adapt a checkpoint (path or shipped name) on samples ``indices`` of ``ds``; write ``out``.

    The new checkpoint keeps the old one's everything, with new weights/affine, a new
    calibration, and one more entry in ``provenance["adapted_on"]``.
    """
    from i2j.checkpoint import load_checkpoint, save_checkpoint
    from i2j.sensor import resolve_model_path
    from i2j.train import _ranges, load_inputs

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
    new_model, info = adapt_model(model, pre, X, Y, config, sigma_scale=old_scale, sigma_bins=old_bins)
    cal = dict(d.get("calibration") or {})
    jinfo = {}
    prov = dict(d.get("provenance") or {})
    for k, j in enumerate(joints):
        ji = info["joints"][k]
        cal[j] = dict(cal.get(j) or {}, sigma_scale=ji["sigma_scale"], on=f"adaptation ({len(indices)} frames, leave-one-out)")
        if cal[j].pop("value_map", None) is not None:
            # the map corrected the old network's reading; the adapted line is fitted on the
            # network's own output and replaces it (a map on top would correct twice)
            msg = f"joint {j}: the value map of the model was dropped; the adaptation's line replaces it"
            warnings.warn(msg, stacklevel=2)
            prov["warnings"] = list(prov.get("warnings") or []) + [msg]
        jinfo[j] = {kk: ji[kk] for kk in ("gain", "offset", "mae_before", "mae_after", "sigma_scale")}
    prov["adapted_on"] = list(prov.get("adapted_on") or []) + [{
        "dataset": str(ds.root), "dataset_name": Path(str(ds.root)).name, "range": _ranges(indices),
        "n": len(indices), "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": dict(vars(config or AdaptConfig())), "joints": jinfo}]
    new = {k: v for k, v in d.items() if k not in ("format", "format_version", "saved", "train_state")}
    new.update(state_dict={k: v.detach().clone() for k, v in new_model.state_dict().items()},
               calibration=cal, provenance=prov)
    save_checkpoint(out, new)
    return {"checkpoint": str(out), "model": str(path), "n": len(indices), "range": _ranges(indices),
            "seconds": round(time.time() - t0, 2), "joints": jinfo}


def cli(args: argparse.Namespace) -> dict:
    """``i2j adapt --model MODEL --data DIR --out MODEL.pt [--range START:STOP]``."""
    from rig.dataset import Dataset
    from i2j.train import parse_range

    ds = Dataset(args.data)
    idx = parse_range(getattr(args, "adapt_range", None), len(ds), "--range") or list(range(len(ds)))
    cfg = AdaptConfig()
    if getattr(args, "head_steps", None) is not None:
        cfg.head_steps = args.head_steps
    if getattr(args, "full_steps", None) is not None:
        cfg.full_steps = args.full_steps
    return adapt_checkpoint(args.model, ds, idx, args.out, cfg)
