"""The paper's experiments (CRV 2024) beside its figures: the robustness table of a model trained
with the perturbations as augmentation against one without (:func:`compare_augmented`), and the
backbone table (:func:`compare_backbones`; backbones that cannot be built here — torchvision
missing — are rows that say so). ``i2j evaluate``'s "paper experiments" options run them.

Angles in rad, times in s.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

from i2j.errors import ArchitectureError, EvaluationError
from i2j.evaluate.evaluation import evaluate, split_train_val, train_once
from i2j.learn.train import TrainConfig
from i2j.perturb import PERTURBATIONS
from i2j.sensor.models import canonical_arch
from rig.errors import I2JError

# What the paper reports (CRV 2024), for the report's side-by-side tables.
PAPER = {
    "test_mse": 0.008,  # rad²
    "lt_0.05": 0.40,  # share of errors < 0.05 rad
    "gt_0.15": 0.10,  # share of errors > 0.15 rad
    "kfold_mae": (0.03, 0.04),  # rad, range over the 10 folds
    "perturbed_mae_below": 0.4,  # rad, every perturbation
    "seconds_per_image": 0.7,  # RTX 3060
    "backbones_test_mse": {  # rad²
        "inception_v3": 0.0286,
        "densenet201": 0.0106,
        "densenet121": 0.0198,
        "efficientnet_b0": 4.12,
        "mobilenet_v2": 0.0592,
    },
}
# The paper's backbones, then ours; the order of the backbone table.
BACKBONE_ORDER = ("inception_v3", "densenet201", "densenet121", "efficientnet_b0", "mobilenet_v2", "vgg16", "fast")


def compare_augmented(ds, train_idx: Sequence[int], test_idx: Sequence[int], config, *,
                      perturbations: Sequence[str] = PERTURBATIONS, out_dir: Path | None = None,
                      batch: int = 32, truth: str = "label", progress: bool = False) -> dict[str, Any]:
    """Train the same recipe without and with the perturbations as augmentation; evaluate both,
    clean and under each perturbation, on ``test_idx``. Returns ``{"without": summary,
    "with": summary, "train": [a, b], "test": [a, b]}``."""
    tr, va = split_train_val(train_idx)
    out: dict[str, Any] = {"train": [int(min(train_idx)), int(max(train_idx)) + 1],
                           "test": [int(min(test_idx)), int(max(test_idx)) + 1]}
    for key, aug in (("without", []), ("with", list(perturbations))):
        cfg = replace(config, augment=aug)
        if progress:
            print(f"robustness: training {'with' if aug else 'without'} augmentation", file=sys.stderr)
        t0 = time.perf_counter()
        res = train_once(ds, tr, va, cfg, None if out_dir is None else out_dir / f"augment_{key}.pt", progress)
        s = evaluate(res.sensor, ds, test_idx, perturb=list(perturbations), batch=batch, truth=truth,
                     progress=progress)
        s["train_seconds"] = time.perf_counter() - t0
        s["augment"] = aug
        out[key] = s
    return out


def backbone_config(arch: str, config):
    """The recipe of the backbone table for ``arch``: the paper's preset (Adam 1e-4 then 1e-5, batch
    16, MSE) for the paper's networks, our ``default`` preset for ``fast``; ``config``'s epochs
    and seed for all, each architecture at its own input size. A VGG-16 weights file in
    ``config`` is kept for vgg16 only (it fits nothing else)."""
    preset = "default" if arch == "fast" else "paper"
    return TrainConfig.from_preset(preset, arch=arch, epochs=config.epochs, seed=config.seed,
                                   weights=config.weights if arch == "vgg16" else None,
                                   threads=config.threads)


def compare_backbones(ds, train_idx: Sequence[int], test_idx: Sequence[int], config,
                      archs: Sequence[str] = BACKBONE_ORDER, *, out_dir: Path | None = None, batch: int = 32,
                      truth: str = "label", progress: bool = False) -> dict[str, Any]:
    """Train the recipe with each architecture on ``train_idx`` and evaluate on ``test_idx``.

    An architecture that cannot be built here (its package missing) is a row with
    ``"available": False`` and the message saying what to install. Returns
    ``{"rows": {arch: {"available", "test_mse", "test_mae", "paper_test_mse", ...}}}``."""
    tr, va = split_train_val(train_idx)
    rows: dict[str, Any] = {}
    for arch in archs:
        row: dict[str, Any] = {"paper_test_mse": PAPER["backbones_test_mse"].get(arch)}
        try:
            cfg = backbone_config(arch, config)
            if progress:
                print(f"backbones: training {arch}", file=sys.stderr)
            t0 = time.perf_counter()
            res = train_once(ds, tr, va, cfg, None if out_dir is None else out_dir / f"backbone_{arch}.pt", progress)
            secs = time.perf_counter() - t0
        except ArchitectureError as e:
            row.update(available=False, error=str(e))
            rows[arch] = row
            continue
        s = evaluate(res.sensor, ds, test_idx, batch=batch, truth=truth)
        row.update(available=True, test_mse=s["overall"]["mse"], test_mae=s["overall"]["mae"],
                   joints=s["joints"], ms_per_image=s.get("ms_per_image"), train_seconds=secs,
                   epochs=cfg.epochs, pretrained=bool(cfg.weights))
        rows[arch] = row
    return {"rows": rows, "train": [int(min(train_idx)), int(max(train_idx)) + 1],
            "test": [int(min(test_idx)), int(max(test_idx)) + 1]}


def backbone_list(spec: str) -> list[str]:
    """``--backbones``: ``"all"`` or a comma list of architecture names → canonical names, in order."""
    if spec.strip() == "all":
        return list(BACKBONE_ORDER)
    out = []
    for s in spec.split(","):
        s = s.strip()
        if s:
            try:
                a = canonical_arch(s)
            except I2JError as e:
                raise EvaluationError(f"--backbones: {e}") from None
            if a not in out:
                out.append(a)
    return out
