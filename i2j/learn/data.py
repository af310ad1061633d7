"""Data for learning and scoring: sample ranges, network inputs decoded once, the sensor's
readings of a data set's frames (clean or perturbed) and the reference values they are scored on.

Perturbed images are drawn from ``np.random.default_rng([seed, perturbation number, sample
index])``, so a reading does not depend on the batch size or on which other perturbations ran.
"""

from __future__ import annotations

import sys
import time
from typing import Any, Sequence

import numpy as np

from i2j.errors import EvaluationError, TrainError
from i2j.perturb import PERTURBATIONS, gamma_table, parse_names, perturb as apply_perturbation
from i2j.sensor.preprocess import Preprocess

#: the condition name of the unperturbed images
CLEAN = "clean"



def parse_range(text: str | None, n: int, what: str = "range") -> list[int] | None:
    """``"START:STOP"`` (0-based, STOP exclusive; either may be empty) → indices, or None."""
    if text is None:
        return None
    try:
        a, b = (text.split(":") + [""])[:2] if ":" in text else (None, None)
        if a is None:
            raise ValueError
        lo = int(a) if a.strip() else 0
        hi = int(b) if b.strip() else n
    except ValueError:
        raise TrainError(f"{what} {text!r} is not START:STOP (0-based sample indices, STOP exclusive)") from None
    lo, hi = (lo + n if lo < 0 else lo), (hi + n if hi < 0 else hi)
    if not (0 <= lo < hi <= n):
        raise TrainError(f"{what} {text!r} is outside the data set's 0:{n}")
    return list(range(lo, hi))


def _bar(indices: Sequence[int], progress: bool, desc: str):
    """``indices``, behind a progress bar on stderr where ``progress``."""
    if not progress:
        return indices
    from tqdm import tqdm

    return tqdm(indices, desc=desc, unit="img", file=sys.stderr, leave=False)


def load_inputs(ds, indices: Sequence[int], pre: Preprocess, progress: bool = False) -> np.ndarray:
    """Samples ``indices`` of a :class:`rig.dataset.Dataset` → uint8 [N, H, W, 3] network inputs."""
    it = _bar(indices, progress, "load")
    return pre.batch_uint8([ds.image(i) for i in it]) if len(indices) else pre.batch_uint8([])


#: the random stream of the exposure copies' powers (apart from every other draw of a training)
EXPOSURE_STREAM = 7919


def exposure_powers(indices: Sequence[int], exposure: float, seed: int) -> np.ndarray:
    """``[N, 2]`` tone-curve powers of each sample's two exposure copies (:func:`exposed_inputs`):
    a darkening one ``exposure ** u`` and a brightening one ``exposure ** -v``, u and v uniform in
    [0, 1] drawn from ``np.random.default_rng([seed, EXPOSURE_STREAM, index])`` (so a sample's
    copies do not depend on which others are loaded)."""
    out = np.ones((len(indices), 2))
    for n, i in enumerate(indices):
        u = np.random.default_rng([int(seed), EXPOSURE_STREAM, int(i)]).random(2)
        out[n] = (exposure ** u[0], exposure ** -u[1])
    return out


def exposed_inputs(ds, indices: Sequence[int], pre: Preprocess, exposure: float, seed: int,
                   progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``(X, copies)``: uint8 ``[N, H, W, 3]`` network inputs of samples ``indices`` (as
    :func:`load_inputs`) and ``[2, N, H, W, 3]`` the same under two exposure changes each
    (:func:`exposure_powers`): the lookup table ``floor(255 · (v / 255) ** power)`` on the whole
    frame, then the crop and resize, as a camera's exposure reaches the input. Applied after the
    resize instead, a power is what the ``gamma`` input map undoes; before it, the dark levels it
    crushes are lost before the area average, which is what the network must learn to read past.
    Each frame is read once for its three inputs; only the small inputs are kept."""
    powers = exposure_powers(indices, exposure, seed)
    X = np.zeros((len(indices), pre.height, pre.width, 3), np.uint8)
    out = np.zeros((2,) + X.shape, np.uint8)
    for n, i in enumerate(_bar(indices, progress, "load with exposure copies")):
        frame = ds.image(i)
        X[n] = pre.image(frame, f"image {i}")
        for k in range(2):
            out[k, n] = pre.image(gamma_table(1.0 / powers[n, k])[frame], f"image {i}")
    return X, out


def index_ranges(idx: Sequence[int]) -> str:
    """Sample indices → ``"START:STOP"`` where they run without a gap, else a comma list."""
    idx = list(idx)
    if not idx:
        return ""
    if idx == list(range(idx[0], idx[-1] + 1)):
        return f"{idx[0]}:{idx[-1] + 1}"
    return ",".join(str(i) for i in idx)


def joint_columns(sensor_joints: Sequence[str], ds_joints: Sequence[str], where: str) -> list[int]:
    missing = [j for j in sensor_joints if j not in ds_joints]
    if missing:
        raise EvaluationError(
            f"the model reads joints {list(sensor_joints)} but {where} has {list(ds_joints)} "
            f"(missing: {', '.join(missing)}); evaluate on a data set of the same rig"
        )
    return [list(ds_joints).index(j) for j in sensor_joints]


def truth_of(ds, indices: Sequence[int], joints: Sequence[str], truth: str = "label") -> np.ndarray:
    """Reference values ``[N, J]`` rad of ``indices`` for ``joints``: the labels (commanded values,
    as the paper scores), or with ``truth="true"`` the true values (simulation; NaN where unknown)."""
    if truth not in ("label", "true"):
        raise EvaluationError(f"truth {truth!r}: use 'label' (the commanded value, the paper's) or 'true'")
    cols = joint_columns(joints, ds.joints, str(getattr(ds, "root", "the data set")))
    y = ds.labels(true=(truth == "true"))
    idx = np.asarray(list(indices), dtype=np.int64)
    if truth == "true" and not np.isfinite(y[idx][:, cols]).any():
        raise EvaluationError(f"{getattr(ds, 'root', 'the data set')} has no true values (a real rig's): "
                              "evaluate against the labels (--truth label)")
    return y[idx][:, cols]


def _progress(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="img", file=sys.stderr, leave=False)


def predict_conditions(sensor, ds, indices: Sequence[int], conditions: Sequence[str | None] = (None,),
                       batch: int = 32, seed: int = 0, progress: bool = False,
                       workers: int | None = None) -> dict[str, dict[str, Any]]:
    """Predict every sample of ``indices`` under each condition (None: the clean image).

    Each image is read once and perturbed for every condition. Returns per condition name
    (``"clean"`` for None) ``{"pred": [N,J], "sigma": [N,J], "seconds": total predict time}``
    (the batches' predict times summed: with workers they overlap, so it is compute per image,
    not the wall time). ``workers``: threads that each take a whole batch (read, perturb, predict; OpenCV and the
    engines release the GIL) while the next are read, at most ``workers`` batches in flight; 0:
    one batch after the other in this thread; None (default): the usable cores where a core is
    free (:func:`i2j.sensor.engine.free_core`), else 0. The batches are the same either way, so
    are the readings, bit for bit.
    """
    names = [CLEAN if c is None else c for c in conditions]
    for c in names:
        if c != CLEAN and c not in PERTURBATIONS:
            parse_names([c])  # raises the clear message
    idx = [int(i) for i in indices]
    out = {c: {"pred": [], "sigma": [], "seconds": 0.0} for c in names}
    bar = _progress(len(idx) * len(names), "evaluate", progress)
    chunks = [idx[b0 : b0 + batch] for b0 in range(0, len(idx), batch)]
    try:
        for chunk, got in _batches(lambda ch: _predict_chunk(sensor, ds, ch, names, seed), chunks, workers):
            for c, (v, s, dt) in got.items():
                out[c]["seconds"] += dt
                out[c]["pred"].append(np.asarray(v, dtype=np.float64))
                out[c]["sigma"].append(None if s is None else np.asarray(s, dtype=np.float64))
            if bar is not None:
                bar.update(len(chunk) * len(names))
    finally:
        if bar is not None:
            bar.close()
    j = len(sensor.joints)
    for c in names:
        preds = out[c]["pred"]
        sig = out[c]["sigma"]
        out[c]["pred"] = np.concatenate(preds) if preds else np.zeros((0, j))
        out[c]["sigma"] = None if (not sig or any(s is None for s in sig)) else np.concatenate(sig)
    return out


def _predict_chunk(sensor, ds, chunk: list[int], names: list[str], seed: int) -> dict[str, tuple]:
    """One batch's ``{condition: (values, sigma, predict seconds)}``: its images read once."""
    images = [ds.image(i) for i in chunk]
    got = {}
    for c in names:
        if c == CLEAN:
            batch_imgs = images
        else:
            k = PERTURBATIONS.index(c)
            batch_imgs = [apply_perturbation(im, c, np.random.default_rng([seed, k, i])) for im, i in zip(images, chunk)]
        t0 = time.perf_counter()
        v, s = sensor.predict(batch_imgs)
        got[c] = (v, s, time.perf_counter() - t0)
    return got


def _batches(work, chunks: list, workers: int | None):
    """``(chunk, work(chunk))`` in order; with ``workers`` (None: see :func:`predict_conditions`)
    threads, up to that many chunks in flight. A chunk's error is raised at its turn."""
    from i2j.sensor.engine import free_core, usable_cores

    n = (usable_cores() if free_core() else 0) if workers is None else max(0, int(workers))
    if n == 0 or len(chunks) < 2:
        for ch in chunks:
            yield ch, work(ch)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=n, thread_name_prefix="predict-batch") as pool:
        ahead = [pool.submit(work, ch) for ch in chunks[:n]]
        try:
            for k, ch in enumerate(chunks):
                got = ahead.pop(0).result()
                if k + n < len(chunks):
                    ahead.append(pool.submit(work, chunks[k + n]))
                yield ch, got
        finally:
            for f in ahead:
                f.cancel()
