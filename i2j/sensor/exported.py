"""The exported form of a checkpoint: its network as ONNX, and beside it what serving needs.

Made on the user's machine from the checkpoint (never downloaded), once, the first time a
checkpoint is loaded for the ``onnx`` engine, and cached, keyed by the checkpoint file's SHA-256:

    <stem>-<sha256[:16]>.onnx   the network (``torch.onnx.export``, opset 17, TorchScript exporter,
                                input ``x`` float32 [n, 3, H, W], outputs ``value``, ``log_sigma``
                                [n, J], the batch dimension free)
    <stem>-<sha256[:16]>.json   the sidecar: ``format`` "i2j-exported", ``format_version``,
                                ``checkpoint_sha256``, ``onnx_sha256``, ``source`` (the checkpoint's
                                path), ``opset``, ``torch``, and ``checkpoint``: the checkpoint's dict
                                without its weights and optimiser state (joints, arch, preprocess,
                                calibration with its read-out stages, blind_sigma, config, ...)

so a cached load needs neither torch nor the ``.pt`` file's unpickling. Where: the folder
``$I2J_CACHE_DIR`` when that is set; else ``.i2j-cache/`` beside the checkpoint where that folder
can be written, else the user's cache folder (``$XDG_CACHE_HOME/i2j``, default ``~/.cache/i2j``;
an installed package's folder is often read-only). A changed checkpoint has another hash, so its
old entry is never used (and is removed when the new one is written); a damaged entry (unreadable
sidecar, another format, an ``.onnx`` whose hash is not the sidecar's) is refused
(:class:`CacheDamaged`) and made again from the checkpoint. The sidecar is written last, each file
by a rename, so an entry is whole or absent; two processes exporting at once write the same bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from i2j.cache_dir import BESIDE, CACHE_ENV  # noqa: F401  (BESIDE: this module's name for it too)
from i2j.cache_dir import cache_dirs as shared_cache_dirs
from i2j.errors import CheckpointError

FORMAT = "i2j-exported"
FORMAT_VERSION = 1
OPSET = 17
#: the checkpoint's keys that stay out of the sidecar: the weights are in the .onnx, the optimiser
#: state serves only ``i2j train --resume``
NOT_IN_SIDECAR = ("state_dict", "train_state")


class CacheDamaged(CheckpointError):
    """A cache entry that cannot be trusted (it is made again from the checkpoint)."""


@dataclass(frozen=True)
class Entry:
    """One cache entry: the ``.onnx`` and its sidecar's contents."""

    onnx: Path
    meta: dict

    @property
    def checkpoint(self) -> dict:
        return self.meta["checkpoint"]


def sha256(path: str | os.PathLike) -> str:
    """The file's SHA-256, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cache_dirs(checkpoint: str | os.PathLike) -> list[Path]:
    """The folders an entry of ``checkpoint`` is looked for in, in order (``i2j.cache_dir``)."""
    return shared_cache_dirs(Path(checkpoint).resolve().parent)


def _stem(checkpoint: str | os.PathLike, digest: str) -> str:
    return f"{Path(checkpoint).stem}-{digest[:16]}"


def find(checkpoint: str | os.PathLike, digest: str) -> Entry | None:
    """The cached entry of the checkpoint whose hash is ``digest``, or None where there is none.
    Raises :class:`CacheDamaged` naming the file where one is there but cannot be trusted."""
    for d in cache_dirs(checkpoint):
        side = d / f"{_stem(checkpoint, digest)}.json"
        if side.is_file():
            return _read_entry(side, digest)
    return None


def _read_entry(side: Path, digest: str) -> Entry:
    onnx = side.with_suffix(".onnx")
    try:
        meta = json.loads(side.read_text())
    except (OSError, ValueError) as e:
        raise CacheDamaged(f"{side} is not readable JSON ({type(e).__name__})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise CacheDamaged(f"{side} is not an {FORMAT} v{FORMAT_VERSION} sidecar")
    if meta.get("checkpoint_sha256") != digest or not isinstance(meta.get("checkpoint"), dict):
        raise CacheDamaged(f"{side} does not describe this checkpoint")
    if not onnx.is_file() or sha256(onnx) != meta.get("onnx_sha256"):
        raise CacheDamaged(f"{onnx} is missing or not the file its sidecar describes")
    return Entry(onnx, meta)


def sidecar_checkpoint(ckpt: dict) -> dict:
    """The checkpoint's dict without its weights and optimiser state, JSON-ready (tuples as lists)."""
    d = {k: v for k, v in ckpt.items() if k not in NOT_IN_SIDECAR}
    try:
        return json.loads(json.dumps(d))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"the checkpoint's settings do not fit a JSON sidecar ({e}): "
                              "the file is damaged or not from 'i2j train'; use engine='torch'") from None


def export(model, ckpt: dict, checkpoint: str | os.PathLike, digest: str) -> Entry:
    """Export ``model`` (the checkpoint's network, eval mode) and write its entry into the first
    folder of :func:`cache_dirs` that can be written; removes the checkpoint's older entries there."""
    errors = []
    for d in cache_dirs(checkpoint):
        try:
            d.mkdir(parents=True, exist_ok=True)
            return _write_entry(model, ckpt, checkpoint, digest, d)
        except OSError as e:
            errors.append(f"{d}: {e.strerror or e}")
    raise CheckpointError(f"no folder to cache the exported form of {checkpoint} in ({'; '.join(errors)}): "
                          f"set {CACHE_ENV} to a writable folder, or use engine='torch'")


def _write_entry(model, ckpt: dict, checkpoint, digest: str, d: Path) -> Entry:
    stem = _stem(checkpoint, digest)
    onnx, side = d / f"{stem}.onnx", d / f"{stem}.json"
    fd, tmp = tempfile.mkstemp(prefix=f".{stem}.", suffix=".onnx.tmp", dir=d)
    os.close(fd)
    try:
        torch_version = _export_onnx(model, ckpt, tmp)
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would keep a shared cache to its writer
        meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "checkpoint_sha256": digest,
                "onnx_sha256": sha256(tmp), "source": str(Path(checkpoint).resolve()), "opset": OPSET,
                "torch": torch_version, "checkpoint": sidecar_checkpoint(ckpt)}
        os.replace(tmp, onnx)
        fd, tmp = tempfile.mkstemp(prefix=f".{stem}.", suffix=".json.tmp", dir=d)
        with os.fdopen(fd, "w") as f:
            json.dump(meta, f)
        os.chmod(tmp, 0o644)
        os.replace(tmp, side)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    _prune(d, checkpoint, stem)
    return Entry(onnx, meta)


def _export_onnx(model, ckpt: dict, path: str) -> str:
    """``torch.onnx.export`` of ``model`` at the checkpoint's input size to ``path``; torch's version."""
    import warnings

    import torch

    pre = ckpt["preprocess"]
    x = torch.zeros(1, 3, int(pre["height"]), int(pre["width"]))
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notes: the export is checked, not trusted
        torch.onnx.export(model.eval(), (x,), path, input_names=["x"], output_names=["value", "log_sigma"],
                          dynamic_axes={"x": {0: "n"}, "value": {0: "n"}, "log_sigma": {0: "n"}},
                          opset_version=OPSET, dynamo=False)
    return str(torch.__version__)


def remove(entry: Entry) -> None:
    """Delete an entry's files (an export that failed its check against torch)."""
    for p in (entry.onnx.with_suffix(".json"), entry.onnx):
        try:
            p.unlink()
        except OSError:
            pass


def _prune(d: Path, checkpoint, keep: str) -> None:
    """Remove the entries in ``d`` made from the same checkpoint file with another hash."""
    src = str(Path(checkpoint).resolve())
    for side in d.glob(f"{Path(checkpoint).stem}-*.json"):
        if side.stem == keep:
            continue
        try:
            if json.loads(side.read_text()).get("source") != src:
                continue
        except (OSError, ValueError):
            pass  # a damaged sidecar of this stem: removed with its .onnx
        for p in (side, side.with_suffix(".onnx")):
            try:
                p.unlink()
            except OSError:
                pass
