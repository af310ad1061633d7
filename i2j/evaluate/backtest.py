"""The rolling-origin backtest: how a recipe reads the *next* photographs, at several origins.

The real rig drifts and jumps at unpredictable times, so one train/test split cannot choose a
recipe (DESIGN.md, "The physics that bounds the figures"). For each origin ``o`` a recipe is
fitted on samples before ``o`` only (time order, oldest first) and scored on the next
``horizon`` samples; with ``adapt = n`` it is then adapted on samples ``o … o+n−1`` and scored on
``o+n … o+horizon−1``. The nearest-neighbour baseline (:func:`knn_recipe` with its defaults: 3-NN
over the newest 100) runs on the same protocol, and :func:`table` gives each recipe's figures
per origin, their mean, and the ratio of its MAE to the baseline's.

A *recipe* is a name and a function ``fit(ds, train_idx) -> reader``; a *reader* has
``predict(images) -> (value, sigma)``, rad ``[N, J]`` in the data set's joint order (as
:class:`i2j.sensor.JointSensor`); a recipe that adapts has ``adapt(reader, ds, adapt_idx,
train_idx) -> reader``. ``ds`` is a :class:`rig.dataset.Dataset` (or anything with ``joints``,
``labels()``, ``image(i)`` and ``len``). A preset (:mod:`i2j.learn.presets`) is a recipe by
:func:`preset_recipe`; ``i2j backtest`` (i2j/cli/backtest.py) runs one beside the baseline. With
``perturb`` the test block is read again under each of the paper's perturbations (:mod:`i2j.perturb`,
seeded per sample as ``i2j evaluate --perturb`` does).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from i2j.evaluate.metrics import per_joint
from i2j.learn.knn_fit import adapt_knn, fit_knn, knn_options
from i2j.sensor.knn import KnnFeatures, features

#: The figures the table shows per origin, and their mean over origins.
KEYS = ("mae", "median", "lt_0.05", "cover_2s")
#: The targets of issue 16 on joint b: MAE ≤ 0.85 × the baseline's on every origin; the mean 2σ
#: coverage over origins within 90–97 %.
TARGET_RATIO = 0.85
TARGET_COVER = (0.90, 0.97)


@dataclass(frozen=True)
class Recipe:
    """A way to build a reader from the samples before an origin (and, optionally, to adapt it)."""

    name: str
    fit: Callable[[Any, list[int]], Any]
    adapt: Callable[[Any, Any, list[int], list[int]], Any] | None = None


class CachedImages:
    """A data set whose images are read from disk once (a backtest reads each many times)."""

    def __init__(self, ds) -> None:
        self.ds, self.joints, self.root = ds, list(ds.joints), getattr(ds, "root", None)
        self._images: dict[int, np.ndarray] = {}
        self._labels = np.asarray(ds.labels(), np.float64)

    def __len__(self) -> int:
        return len(self.ds)

    def labels(self, true: bool = False) -> np.ndarray:
        return self.ds.labels(true) if true else self._labels

    def image(self, i: int) -> np.ndarray:
        i = int(i)
        if i not in self._images:
            self._images[i] = self.ds.image(i)
        return self._images[i]

    def images(self, indices: Sequence[int] | None = None):
        for i in (range(len(self)) if indices is None else indices):
            yield self.image(i)


def check_draws(draws: int, perturb: Sequence[str]) -> int:
    """``draws`` as an int: at least 1, and more than 1 only with perturbations to draw."""
    if isinstance(draws, bool) or not isinstance(draws, (int, np.integer)) or draws < 1:
        raise ValueError(f"draws {draws!r}: give a whole number ≥ 1 (reads of each perturbed sample)")
    if draws > 1 and not perturb:
        raise ValueError(f"draws {draws}: more than one draw needs perturbations to read")
    return int(draws)


def check_origins(origins: Sequence[int], n: int, horizon: int, adapt: int) -> list[int]:
    """The origins as ints, each with at least one sample before it and one to score after."""
    out = [int(o) for o in origins]
    if not out:
        raise ValueError("a backtest needs at least one origin")
    for o in out:
        if not 1 <= o or o + adapt >= min(n, o + horizon):
            raise ValueError(f"origin {o}: needs samples before it and at least one to score in "
                             f"{o + adapt}:{min(n, o + horizon)} (data set of {n}, horizon {horizon}, adapt {adapt})")
    if adapt < 0 or horizon < 1:
        raise ValueError(f"horizon {horizon} must be ≥ 1 and adapt {adapt} ≥ 0")
    return out


def _score(reader, ds, test_idx: list[int], perturb: Sequence[str], draws: int = 1) -> dict:
    """The reader on ``test_idx``, clean and under each perturbation: ``{condition: (value, σ)}``,
    ``[N, J]`` clean and ``[draws·N, J]`` perturbed (draw ``d`` of sample ``i`` under perturbation
    ``k`` seeded ``(d, k, i)``: draw 0 is ``i2j evaluate --perturb``'s, draws in order; a
    perturbation without randomness, :data:`i2j.perturb.RANDOM`, is read once and repeated)."""
    from i2j.perturb import PERTURBATIONS, RANDOM, perturb as apply

    images = [ds.image(i) for i in test_idx]
    out = {"clean": reader.predict(images)}
    for name in perturb:
        k = PERTURBATIONS.index(name)
        reads = [reader.predict([apply(im, name, np.random.default_rng([d, k, i])) for im, i in zip(images, test_idx)])
                 for d in range(draws if name in RANDOM else 1)]
        reads = reads * (draws // len(reads))
        out[name] = tuple(None if any(x is None for x in r) else np.concatenate(r) for r in zip(*reads))
    return out


def run_origin(ds, recipe: Recipe, origin: int, horizon: int = 100, adapt: int = 0, start: int = 0,
               perturb: Sequence[str] = (), draws: int = 1) -> dict:
    """One origin: fit on ``start … origin−1``, adapt on the next ``adapt``, score on the rest
    (and under each of ``perturb``: ``"perturbed": {name: per-joint figures}``, over ``draws``
    random draws of the perturbation per sample: an occluder's place moves the error by more than
    the targets' margins, so one draw a sample is a noisy estimate)."""
    check_draws(draws, perturb)
    train_idx = list(range(start, origin))
    stop = min(len(ds), origin + horizon)
    adapt_idx = list(range(origin, origin + adapt))
    test_idx = list(range(origin + adapt, stop))
    t0 = time.perf_counter()
    reader = recipe.fit(ds, train_idx)
    fit_s = time.perf_counter() - t0
    adapt_s = None
    if adapt:
        if recipe.adapt is None:
            raise ValueError(f"recipe {recipe.name!r} does not adapt: run it with adapt 0")
        t1 = time.perf_counter()
        reader = recipe.adapt(reader, ds, adapt_idx, train_idx)
        adapt_s = time.perf_counter() - t1
    read = _score(reader, ds, test_idx, perturb, draws)
    truth = np.asarray(ds.labels(), np.float64)[test_idx]
    value, sigma = read.pop("clean")
    out = {"origin": origin, "train": [start, origin], "adapt": [origin, origin + adapt] if adapt else None,
           "test": [origin + adapt, stop], "fit_s": fit_s, "adapt_s": adapt_s,
           "joints": per_joint(value, sigma, truth, list(ds.joints)),
           "pred": np.asarray(value, np.float64), "sigma": None if sigma is None else np.asarray(sigma, np.float64)}
    if perturb:
        many = np.tile(truth, (draws, 1))
        out["perturbed"] = {c: per_joint(v, s, many, list(ds.joints)) for c, (v, s) in read.items()}
        out["draws"] = int(draws)
    return out


def backtest(ds, recipe: Recipe, origins: Sequence[int] = (500, 600, 700), horizon: int = 100,
             adapt: int = 0, start: int = 0, perturb: Sequence[str] = (), on_origin=None, draws: int = 1) -> dict:
    """Run ``recipe`` at every origin. Returns ``{"recipe", "adapt", "horizon", "origins": [per
    origin :func:`run_origin`], "mean": {joint: {key: mean over origins}}}`` (and with ``perturb``
    ``"mean_perturbed": {name: {joint: {key: mean}}}``, each perturbed sample read ``draws`` times).
    ``on_origin(result)`` is called after each."""
    origins = check_origins(origins, len(ds), horizon, adapt)
    draws = check_draws(draws, perturb)
    per = []
    for o in origins:
        per.append(run_origin(ds, recipe, o, horizon, adapt, start, perturb, draws))
        if on_origin is not None:
            on_origin(per[-1])
    out = {"recipe": recipe.name, "adapt": adapt, "horizon": horizon, "origins": per}
    return _with_means(out | ({"draws": draws} if perturb else {}))


def _with_means(out: dict) -> dict:
    """``out`` with ``"mean"`` (per joint, :data:`KEYS` over its origins) and, where the origins
    were read perturbed, ``"mean_perturbed"`` (per perturbation, the same)."""
    per = out["origins"]
    out["mean"] = _mean_figures([p["joints"] for p in per], KEYS)
    if "perturbed" in per[0]:
        out["mean_perturbed"] = {c: _mean_figures([p["perturbed"][c] for p in per], KEYS) for c in per[0]["perturbed"]}
    return out


def _mean_figures(figs: Sequence[dict], keys: Sequence[str] | None = None) -> dict:
    """``{joint: {key: mean over figs}}`` of several :func:`i2j.evaluate.metrics.per_joint` dicts
    (every key of theirs, or ``keys``)."""
    return {j: {k: float(np.mean([f[j][k] for f in figs])) for k in (keys or figs[0][j])} for j in figs[0]}


def over_seeds(results: Sequence[dict], seeds: Sequence[int]) -> dict:
    """One result from the same recipe's :func:`backtest` run with each training seed of ``seeds``
    (same protocol): each origin's figures, clean and perturbed, are their mean over the seeds,
    with ``"seed_mae": {joint: [MAE of each seed]}`` beside them; ``fit_s`` is the seeds' sum.
    Ratios and targets taken on it are on the seeds' mean (one network on 100 photographs reads
    the next block ±0.05–0.15 rad differently from seed to seed: one seed cannot choose a recipe)."""
    if len(results) != len(seeds) or not results:
        raise ValueError(f"{len(results)} results for seeds {list(seeds)}: give one result per seed")
    tests = {(tuple(tuple(p["test"]) for p in r["origins"]), r.get("draws")) for r in results}
    if len(tests) != 1:
        raise ValueError("the seeds' results were run on different protocols (origins, horizon, adapt or draws)")
    per = []
    for ps in zip(*(r["origins"] for r in results)):
        o = {k: ps[0][k] for k in ("origin", "train", "adapt", "test")}
        o["joints"] = _mean_figures([p["joints"] for p in ps])
        o["seed_mae"] = {j: [float(p["joints"][j]["mae"]) for p in ps] for j in ps[0]["joints"]}
        o["fit_s"] = float(sum(p["fit_s"] for p in ps))
        o["adapt_s"] = None if ps[0]["adapt_s"] is None else float(sum(p["adapt_s"] for p in ps))
        if "perturbed" in ps[0]:
            o["perturbed"] = {c: _mean_figures([p["perturbed"][c] for p in ps]) for c in ps[0]["perturbed"]}
        per.append(o)
    draws = {"draws": results[0]["draws"]} if "draws" in results[0] else {}
    return _with_means({"recipe": results[0]["recipe"], "adapt": results[0]["adapt"], "horizon": results[0]["horizon"],
                        "seeds": [int(s) for s in seeds], "origins": per} | draws)


def ratios(result: dict, baseline: dict, joint: str = "b") -> list[float]:
    """MAE of ``result`` over the baseline's at each origin (the same origins, in order)."""
    a = [p["origin"] for p in result["origins"]]
    b = [p["origin"] for p in baseline["origins"]]
    if a != b or [p["test"] for p in result["origins"]] != [p["test"] for p in baseline["origins"]]:
        raise ValueError(f"the result's origins {a} or test blocks differ from the baseline's {b}: "
                         "run the baseline on the same protocol (origins, horizon, adapt)")
    out = []
    for p, q in zip(result["origins"], baseline["origins"]):
        m, m0 = p["joints"][joint]["mae"], q["joints"][joint]["mae"]
        out.append(m / m0 if m0 > 0 else (1.0 if m == 0 else float("inf")))
    return out


def meets_targets(result: dict, baseline: dict, joint: str = "b") -> dict:
    """Issue 16's unadapted targets: ``{"ratio_ok", "cover_ok", "worst_ratio", "mean_cover"}``."""
    r = ratios(result, baseline, joint)
    c = result["mean"][joint]["cover_2s"]
    return {"ratio_ok": bool(max(r) <= TARGET_RATIO), "cover_ok": bool(TARGET_COVER[0] <= c <= TARGET_COVER[1]),
            "worst_ratio": float(max(r)), "mean_cover": float(c)}


def fmt(x: float, pct: bool = False) -> str:
    """A figure of the tables: rad to 3 decimals, a share (``pct``) in whole percent, "—" where missing."""
    if x is None or not np.isfinite(x):
        return "—"
    return f"{100 * x:.0f} %" if pct else f"{x:.3f}"


def table(results: Sequence[dict], baseline: dict, joint: str = "b") -> str:
    """A markdown table: one row per recipe and origin (and its mean), the baseline's ratio."""
    lines = [f"| recipe ({joint}) | origin | test | MAE | median | < 0.05 | 2σ holds | ratio to 3-NN | fit s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for res in results:
        r = ratios(res, baseline, joint)
        for p, q in zip(res["origins"], r):
            m = p["joints"][joint]
            lines.append(f"| {res['recipe']} | {p['origin']} | {p['test'][0]}–{p['test'][1] - 1} | {fmt(m['mae'])} | "
                         f"{fmt(m['median'])} | {fmt(m['lt_0.05'], True)} | {fmt(m['cover_2s'], True)} | "
                         f"{fmt(q)} | {p['fit_s'] + (p['adapt_s'] or 0):.1f} |")
        mm = res["mean"][joint]
        lines.append(f"| **{res['recipe']}** | mean | | **{fmt(mm['mae'])}** | {fmt(mm['median'])} | "
                     f"{fmt(mm['lt_0.05'], True)} | {fmt(mm['cover_2s'], True)} | worst {fmt(max(r))} | |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------
# The nearest-neighbour recipes (the baseline and its variants).


class KnnSensor:
    """A :class:`i2j.sensor.knn.KnnReader` behind the reader interface: images in, value and σ out."""

    def __init__(self, reader, joints: Sequence[str]) -> None:
        self.reader, self.joints = reader, list(joints)

    def predict(self, images: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        return self.reader.predict(images)


def feature_bank(ds, idx: Sequence[int], spec: KnnFeatures, cache: dict) -> np.ndarray:
    """The features (``spec``) of samples ``idx`` of ``ds``, ``[len(idx), D]`` float32; ``cache``
    keeps them by sample index across calls (the missing ones are computed and added)."""
    missing = [i for i in idx if i not in cache]
    if missing:
        for i, f in zip(missing, features([ds.image(i) for i in missing], spec)):
            cache[i] = f
    return np.stack([cache[i] for i in idx])


def knn_recipe(window: int = 100, k: int = 3, spec: KnnFeatures = KnnFeatures(), weighting: str = "uniform",
               calib: int = 20, level: int = 0, shrink: float = 1.0, adapt_level: int | None = None,
               history: int = 1, dedrift: int = 0, iters: int = 1, shift: bool = False,
               name: str | None = None, trim: float = 0.0) -> Recipe:
    """k-NN over the newest ``window`` samples before the origin (0: all of them), each side's
    reading corrected by the level of its newest ``level`` samples, its labels de-drifted over
    ``dedrift`` samples a side ``iters`` times (:func:`i2j.learn.knn_fit.fit_knn`).
    σ is calibrated on the ``calib`` samples after each of ``history`` pseudo-origins before
    the origin, read by the same reader fitted on the ``window`` before them. Its adaptation puts the new frames in the bank (the oldest dropped so the bank keeps its
    size), calibrates σ on them read from the old bank, and takes the level from the newest
    ``adapt_level`` (default: ``level``)."""
    cache: dict[int, np.ndarray] = {}

    def fit(ds, train_idx):
        idx = train_idx[-(window + calib * history):] if window else train_idx
        labels = np.asarray(ds.labels(), np.float64)[idx]
        bank = feature_bank(ds, idx, spec, cache)
        return KnnSensor(fit_knn(bank, labels, spec, k, weighting, calib, level=level, shrink=shrink,
                                 window=window, history=history, dedrift=dedrift, iters=iters, trim=trim), ds.joints)

    def adapt(reader, ds, adapt_idx, train_idx):
        if shift:
            new = feature_bank(ds, adapt_idx, spec, cache)
            return KnnSensor(adapt_knn(reader.reader, new, np.asarray(ds.labels(), np.float64)[adapt_idx]), ds.joints)
        idx = (train_idx[-window:] if window else train_idx)
        keep = idx[len(adapt_idx):] if window else idx
        all_idx = list(keep) + list(adapt_idx)
        labels = np.asarray(ds.labels(), np.float64)[all_idx]
        lv = level if adapt_level is None else adapt_level
        return KnnSensor(fit_knn(feature_bank(ds, all_idx, spec, cache), labels, spec, k, weighting,
                                 calib=len(adapt_idx), level=lv, shrink=shrink, dedrift=dedrift, iters=iters,
                                 trim=trim), ds.joints)

    label = name or (f"{k}-NN over newest {window or 'all'}" + (f", level of newest {level} a side" if level else "")
                     + (f", de-drifted over {dedrift} a side" if dedrift else ""))
    return Recipe(label, fit, adapt)


def knn_preset_recipe(options: dict, name: str) -> Recipe:
    """:func:`knn_recipe` with a nearest-neighbour preset's options (:func:`i2j.learn.knn_fit.knn_options`)."""
    o = knn_options(options)
    return knn_recipe(window=o["window"], k=o["k"], spec=KnnFeatures.from_dict(o["features"]), weighting=o["weighting"],
                      calib=o["calib"], level=o["level"], history=o["history"], dedrift=o["dedrift"],
                      shift=o["adapt"] == "shift", name=name, trim=o["trim"])


def recipe_label(name: str, init: str | None = None, members: int | None = None, pretrain: int | None = None) -> str:
    """A network preset's recipe name: the preset's, its ensemble's ``members`` and its ``pretrain``
    epochs where they are not the preset's, and where it starts from ``init``, that file's."""
    from pathlib import Path

    return (name + (f" x{members}" if members is not None else "")
            + (f" pre-trained {pretrain}" if pretrain is not None else "") + (f" from {Path(str(init)).name}" if init else ""))


def preset_recipe(name: str, workdir=None, init: str | None = None, data: dict | None = None,
                  label: str | None = None, config: dict | None = None) -> Recipe:
    """The recipe of the preset ``name`` (:data:`i2j.learn.presets.PRESETS`): a nearest-neighbour
    preset as :func:`knn_preset_recipe`, any other as :func:`i2j.learn.recipe.train_preset` (its
    window, de-drifted labels and σ on forward errors) on the samples before the origin, adapted
    by :func:`i2j.learn.adapt.adapt_checkpoint`; its checkpoints go to ``workdir`` (needed).
    ``init``: every training starts from that checkpoint's network weights (``i2j train --init``);
    ``data``: :data:`i2j.learn.presets.DATA_KEYS` over the preset's (e.g. ``{"window": 50}``);
    ``config``: :class:`i2j.learn.train.TrainConfig` fields over the preset's (e.g. ``{"epochs": 90}``)."""
    from pathlib import Path

    from i2j.learn.presets import DATA_KEYS, PRESETS, data_options

    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: choose one of {', '.join(PRESETS)}")
    bad = [k for k in (data or {}) if k not in DATA_KEYS]
    if bad:
        raise ValueError(f"unknown data keys {bad}: choose from {', '.join(DATA_KEYS)}")
    if PRESETS[name].get("arch") == "knn":
        if init:
            raise ValueError(f"preset {name!r} is a nearest-neighbour reader: it has no network weights to --init")
        if (data or {}).get("pretrain"):
            raise ValueError(f"preset {name!r} is a nearest-neighbour reader, with no network to pre-train; "
                             "give pretrain to a network preset")
        return knn_preset_recipe(PRESETS[name].get("model_options"), name)
    if workdir is None:
        raise ValueError(f"preset {name!r} trains a network: give the backtest a workdir for its checkpoints")
    how = {**data_options(name), **(data or {})}
    label = label or recipe_label(name, init)

    def fit(ds, train_idx):
        from i2j.learn.recipe import WindowFit, train_preset
        from i2j.learn.train import TrainConfig

        out = Path(workdir) / f"{label.replace(' ', '_').replace('/', '_')}-{train_idx[-1] + 1}.pt"
        res = train_preset(ds, train_idx, None, TrainConfig.from_preset(name, joints=list(ds.joints), init=init, **(config or {})),
                           WindowFit(**how), out, progress=False)
        res.sensor.checkpoint_path = out
        return res.sensor

    def adapt(sensor, ds, adapt_idx, train_idx):
        from i2j.learn.adapt import adapt_checkpoint
        from i2j.sensor import JointSensor

        out = Path(sensor.checkpoint_path).with_name(Path(sensor.checkpoint_path).stem + f"-adapted{len(adapt_idx)}.pt")
        adapt_checkpoint(str(sensor.checkpoint_path), ds, adapt_idx, out)
        return JointSensor.load(out)

    return Recipe(label, fit, adapt)


def baseline() -> Recipe:
    """Issue 16's baseline (the ``baseline`` preset): 3-NN over the newest 100, crop x 0.25–1 y
    0–0.8, 32×24 area resize, grey, zero mean, unit norm, the mean b of the 3 nearest (σ on a
    forward split of 20)."""
    from i2j.learn.presets import PRESETS

    return knn_preset_recipe(PRESETS["baseline"]["model_options"], "baseline (3-NN over newest 100)")
