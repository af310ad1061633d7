"""One ``.pt`` file per trained model: weights plus everything needed to use and trust them.

Contents (a plain dict of tensors, numbers, strings, lists and dicts, so it loads with
``torch.load(..., weights_only=True)``):

    format, format_version      "i2j-checkpoint", 1
    arch, model_options         architecture name and constructor options
    state_dict                  weights and buffers (out_offset / out_scale: rad per raw unit; empty for arch "knn")
    knn                         arch "knn" only: the nearest-neighbour bank (i2j.sensor.knn.KnnReader.to_dict)
    preprocess                  :class:`i2j.sensor.preprocess.Preprocess` as a dict (input size, crop, ...)
    joints                      joint names, in output order
    config                      the training configuration (:class:`i2j.learn.train.TrainConfig` as a dict)
    calibration                 per joint: sigma_scale (multiplies the network's σ), and the
                                residual statistics it was fitted on (mae, cover_1s, cover_2s, n, on)
    history                     per-epoch dicts (epoch, stage, train_loss, val_mae, ...)
    provenance                  data set, ranges, software version, adapted_on (a list)
    train_state                 optimiser state for ``--resume`` (absent in shipped files)
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import torch

from i2j.errors import CheckpointError
from i2j.sensor.knn import KNN_ARCH
from i2j.sensor.models import JointNet, build_model, canonical_arch
from i2j.sensor.preprocess import Preprocess

FORMAT = "i2j-checkpoint"
FORMAT_VERSION = 1
REQUIRED = ("arch", "state_dict", "preprocess", "joints")


def save_checkpoint(path: str | os.PathLike, ckpt: dict[str, Any]) -> Path:
    """Write ``ckpt`` atomically (temporary file, then rename) so a crash leaves the old file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    d = {"format": FORMAT, "format_version": FORMAT_VERSION, "saved": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    d.update(ckpt)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(d, tmp)
    os.replace(tmp, path)
    return path


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The raw dict of an i2j checkpoint; :class:`CheckpointError` for anything else."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist: pass a .pt written by 'i2j train' "
                              "or a shipped model name (sim, ccr-real)")
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise CheckpointError(f"{path} is not an i2j checkpoint (torch cannot read it: {type(e).__name__}"
                              f"{': ' + first[:160] if first else ''}); train one with 'i2j train'") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        what = "a bare state dict (weights only)" if isinstance(d, dict) and d and all(
            isinstance(v, torch.Tensor) for v in d.values()) else f"a {type(d).__name__}"
        raise CheckpointError(f"{path} is {what}, not an i2j checkpoint: train one with 'i2j train' "
                              "(a torchvision VGG-16 file goes to 'i2j train --arch vgg16 --weights FILE')")
    if int(d.get("format_version", 0)) > FORMAT_VERSION:
        raise CheckpointError(f"{path} is checkpoint format {d.get('format_version')}, newer than this i2j "
                              f"reads ({FORMAT_VERSION}): update i2j")
    missing = [k for k in REQUIRED if k not in d]
    if missing:
        raise CheckpointError(f"{path} lacks {', '.join(missing)}: the file is damaged or not from 'i2j train'")
    return d


def model_from_checkpoint(d: dict, path: str = "checkpoint", arch: str | None = None) -> JointNet:
    """Build the checkpoint's model and load its weights, refusing any mismatch (None for a
    nearest-neighbour checkpoint, arch ``knn``: no network, the bank is read by the sensor)."""
    stored = str(d["arch"])
    if arch is not None and (arch == KNN_ARCH) != (stored == KNN_ARCH) or (
            arch is not None and stored != KNN_ARCH and canonical_arch(arch) != canonical_arch(stored)):
        raise CheckpointError(f"{path} holds a {stored!r} model, not {arch!r}: pass the matching --arch "
                              "or another checkpoint")
    if stored == KNN_ARCH:
        return None
    pre = Preprocess.from_dict(d["preprocess"])
    model = build_model(stored, len(d["joints"]), pre, **dict(d.get("model_options") or {}))
    sd = d["state_dict"]
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    extra = [k for k in sd if k not in own]
    if missing or extra:
        raise CheckpointError(f"{path}: weights do not fit a {stored!r} model ({len(missing)} missing"
                              f"{', e.g. ' + missing[0] if missing else ''}; {len(extra)} unexpected"
                              f"{', e.g. ' + extra[0] if extra else ''})")
    wrong = [k for k in own if tuple(own[k].shape) != tuple(sd[k].shape)]
    if wrong:
        k = wrong[0]
        raise CheckpointError(f"{path}: {k} has shape {tuple(sd[k].shape)}, the {stored!r} model expects "
                              f"{tuple(own[k].shape)}")
    bad = nonfinite_tensors({k: sd[k] for k in own})
    if bad:
        # a NaN weight makes every reading NaN: refuse the file, never run it
        raise CheckpointError(f"{path}: {len(bad)} weight tensor(s) hold NaN or infinite values (first: {bad[0]}); "
                              "the file is damaged or its training diverged: train again or use another checkpoint")
    model.load_state_dict(sd)
    return model.eval()


def load_checkpoint(path: str | os.PathLike, arch: str | None = None) -> tuple[JointNet, dict]:
    """``(model in eval mode, checkpoint dict)``; refuses another ``arch``, missing keys, non-checkpoints."""
    d = read_checkpoint(path)
    return model_from_checkpoint(d, str(path), arch), d


def strip_training_state(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Copy a checkpoint without its optimiser state and without local paths (what ships).

    The data sets' folder names stay in the provenance; their absolute paths (which name the
    machine it was trained on) are dropped.
    """
    d = read_checkpoint(src)
    d.pop("train_state", None)
    prov = dict(d.get("provenance") or {})
    if "dataset" in prov:
        prov["dataset"] = Path(str(prov["dataset"])).name
    prov["adapted_on"] = [dict(a, dataset=Path(str(a.get("dataset", ""))).name) for a in prov.get("adapted_on") or []]
    if isinstance(prov.get("coupled_map"), dict):
        prov["coupled_map"] = dict(prov["coupled_map"], dataset=Path(str(prov["coupled_map"].get("dataset", ""))).name)
    d["provenance"] = prov
    for k in ("format", "format_version", "saved"):
        d.pop(k, None)
    return save_checkpoint(dst, d)


def nonfinite_tensors(tensors) -> list[str]:
    """The names of the floating-point tensors in ``tensors`` (``{name: torch.Tensor}``, e.g. a
    state dict) holding a NaN or an infinite value."""
    return [k for k, v in tensors.items() if v.is_floating_point() and not bool(v.isfinite().all())]
