"""Evaluation on a tiny synthetic data set with a tiny model really trained: summaries, k-fold,
comparisons and the report folder with every file."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from i2j.evaluate.metrics import joint_metrics
from i2j.perturb import PERTURBATIONS
from rig.dataset import Dataset, DatasetWriter

N = 40
SIZE = {"width": 32, "height": 32, "interpolation": "area", "crop": None, "color": "bgr", "mean": None, "std": None}


def bar(qa: float, qb: float, rng: np.random.Generator, w: int = 48, h: int = 32) -> np.ndarray:
    """A grey frame with a dark bar: x position from joint a, tilt from joint b (rad)."""
    img = np.full((h, w, 3), 190, np.uint8)
    cx = int(w / 2 + 0.3 * w * qa)
    x1, y1 = int(cx + 0.8 * h * math.sin(qb)), int(h - 2 - 0.8 * h * math.cos(qb))
    cv2.line(img, (cx, h - 2), (x1, y1), (30, 40, 160), 3)
    return np.clip(img.astype(int) + rng.integers(-6, 7, img.shape), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalds") / "bars"
    rng = np.random.default_rng(0)
    with DatasetWriter(root, ["a", "b"], {"rig": "synthetic bars"}, fsync=False) as w:
        for i in range(N):
            qa, qb = rng.uniform(-1, 1, 2)
            w.append(bar(qa, qb, rng), {"a": qa, "b": qb}, {"a": qa, "b": qb}, t=i / 30)
    return Dataset(root)


def tiny_config(**kw):
    from i2j.learn.train import TrainConfig

    return TrainConfig.from_preset("default", epochs=kw.pop("epochs", 3), input=SIZE, threads=1,
                                   augment=kw.pop("augment", []), **kw)


@pytest.fixture(scope="module")
def model(data, tmp_path_factory):
    from i2j.learn.train import train

    out = tmp_path_factory.mktemp("evalmodel") / "tiny.pt"
    res = train(data, list(range(0, 25)), list(range(25, 30)), tiny_config(epochs=6), out=out, progress=False)
    return res


def test_evaluate_summary_matches_the_metrics_by_hand(data, model):
    from i2j.evaluate.evaluation import evaluate

    sensor = model.sensor
    idx = list(range(30, N))
    s = evaluate(sensor, data, idx, perturb="all", batch=4)
    assert s["count"] == len(idx)
    assert set(s["joints"]) == {"a", "b"}
    for m in s["joints"].values():
        assert {"mae", "mse", "max", "lt_0.05", "gt_0.15", "cover_1s", "cover_2s"} <= set(m)
    assert list(s["perturbed"]) == list(PERTURBATIONS)
    v, sig = sensor.predict([data.image(i) for i in idx])
    y = data.labels()[idx]
    for k, j in enumerate(["a", "b"]):
        ref = joint_metrics(v[:, k], sig[:, k], y[:, k])
        for key in ("mae", "mse", "max", "lt_0.05", "gt_0.15", "cover_1s", "cover_2s"):
            # float32 results differ in the last bits between batch sizes
            assert s["joints"][j][key] == pytest.approx(ref[key], rel=1e-5, abs=1e-9)
    # the perturbations reach the network: the strongest ones move the predictions
    assert any(s["perturbed"][c]["overall"]["mae"] != s["overall"]["mae"] for c in ("gamma_0.2", "occlusion"))


def test_perturbed_figures_do_not_depend_on_batch_size_and_are_seeded(data, model):
    from i2j.evaluate.evaluation import evaluate

    a = evaluate(model.sensor, data, range(30, 36), perturb="impulse,occlusion", batch=2, seed=3)
    b = evaluate(model.sensor, data, range(30, 36), perturb=["impulse", "occlusion"], batch=32, seed=3)
    c = evaluate(model.sensor, data, range(30, 36), perturb=["occlusion"], batch=32, seed=4)
    for name in ("impulse", "occlusion"):
        assert a["perturbed"][name]["overall"]["mae"] == pytest.approx(b["perturbed"][name]["overall"]["mae"], rel=1e-6)
    assert c["perturbed"]["occlusion"]["overall"]["mae"] != pytest.approx(b["perturbed"]["occlusion"]["overall"]["mae"], rel=1e-9)


def test_batches_on_worker_threads_give_the_sequential_readings(data, model, tmp_path):
    """predict_conditions with workers (each a whole batch: read, perturb, predict) against one
    batch after the other: the same readings bit for bit, and a damaged image raised at its turn."""
    import shutil
    import threading

    from i2j.learn.data import predict_conditions
    from rig.errors import DatasetError

    conds = [None, "impulse", "occlusion"]
    seq = predict_conditions(model.sensor, data, range(N), conds, batch=4, workers=0)
    for w in (1, 3):
        par = predict_conditions(model.sensor, data, range(N), conds, batch=4, workers=w)
        for c in ("clean", "impulse", "occlusion"):
            assert np.array_equal(par[c]["pred"], seq[c]["pred"]) and np.array_equal(par[c]["sigma"], seq[c]["sigma"])
    assert not [t for t in threading.enumerate() if t.name.startswith("predict-batch")]  # the threads are gone
    bad = tmp_path / "bad"
    shutil.copytree(data.root, bad)
    victim = bad / Dataset(bad).samples[29].file
    victim.write_bytes(b"not a jpeg")
    with pytest.raises(DatasetError, match="unreadable"):
        predict_conditions(model.sensor, Dataset(bad), range(N), batch=4, workers=3)


def test_refusals(data, model, tmp_path):
    from i2j.errors import EvaluationError
    from i2j.evaluate.evaluation import evaluate
    from i2j.learn.data import truth_of
    from i2j.perturb import PerturbationError

    with pytest.raises(EvaluationError, match="outside"):
        evaluate(model.sensor, data, [0, N + 5])
    with pytest.raises(EvaluationError, match="no samples"):
        evaluate(model.sensor, data, [])
    with pytest.raises(PerturbationError, match="unknown perturbation 'fog'"):
        evaluate(model.sensor, data, [0], perturb="fog")
    with pytest.raises(EvaluationError, match="missing: c"):
        truth_of(data, [0], ["a", "c"])
    # a data set of another rig: its joints are not the model's
    other = tmp_path / "other"
    with DatasetWriter(other, ["x"], fsync=False) as w:
        w.append(np.zeros((8, 8, 3), np.uint8), {"x": 0.0})
    with pytest.raises(EvaluationError, match="reads joints"):
        evaluate(model.sensor, Dataset(other), [0])


def test_kfold_trains_one_model_per_contiguous_fold(data):
    from i2j.evaluate.evaluation import kfold

    kf = kfold(data, list(range(N)), 4, tiny_config(epochs=1))
    assert kf["k"] == 4 and kf["shuffle"] is False
    assert [r["test"] for r in kf["folds"]] == [[0, 10], [10, 20], [20, 30], [30, 40]]
    assert all(r["count"] == 10 for r in kf["folds"])
    assert kf["mae"]["min"] <= kf["mae"]["mean"] <= kf["mae"]["max"]
    assert len(kf["errors"]) == 4 and np.asarray(kf["errors"][0]).shape == (10, 2)
    # each fold's model trained on every fold but its own and the one before it in time, which validated
    def indices(text):
        out = set()
        for part in text.split(","):
            lo, _, hi = part.partition(":")
            out |= set(range(int(lo), int(hi))) if hi else {int(lo)}
        return out

    for r in kf["folds"]:
        a, b = r["test"]
        val = set(range(30, 40)) if a == 0 else set(range(a - 10, a))
        assert indices(r["validated_on"]) == val
        assert indices(r["trained_on"]) == set(range(N)) - set(range(a, b)) - val
        assert r["history"] and r["history"][-1]["epoch"] == 1


def test_first_block_feature_maps_of_vgg16():
    from i2j.sensor.models import build_model
    from i2j.sensor.preprocess import Preprocess
    from i2j.evaluate.report import first_block_maps

    pre = Preprocess(32, 32, "nearest", None, "rgb")
    m = build_model("vgg16", 1, pre).eval()
    maps = first_block_maps(m, pre([np.full((20, 30, 3), 100, np.uint8)]))
    assert maps.shape == (64, 32, 32)  # block 1: conv1_2's 64 channels at full resolution, before the pool


def test_cli_report_writes_every_file(data, model, tmp_path):
    from i2j.cli import main
    from i2j.evaluate.report import FILES

    rep = tmp_path / "report"
    out = tmp_path / "summary_stdout.json"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["evaluate", "--model", str(model.checkpoint_path), "--data", str(data.root), "--range", "30:40",
                     "--report", str(rep), "--kfold", "3", "--train-epochs", "1", "--compare-augmented",
                     "--train-range", "0:30", "--backbones", "fast,densenet121", "--json"])
    assert code == 0
    out.write_text(buf.getvalue())
    summary = json.loads(buf.getvalue())
    assert summary["count"] == 10 and set(summary["joints"]) == {"a", "b"}
    for f in FILES + ("kfold.png", "backbones.png"):
        p = rep / f
        assert p.is_file() and p.stat().st_size > 200, f
        if f.endswith(".png"):
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    on_disk = json.loads((rep / "summary.json").read_text())
    assert set(on_disk["perturbed"]) == set(PERTURBATIONS)  # a report evaluates every perturbation
    assert on_disk["kfold"]["k"] == 3 and len(on_disk["kfold"]["folds"]) == 3
    assert set(on_disk["augmentation"]) >= {"with", "without"}
    assert on_disk["augmentation"]["with"]["augment"] == list(PERTURBATIONS)
    rows = on_disk["backbones"]["rows"]
    assert rows["fast"]["available"] and rows["fast"]["test_mse"] >= 0
    from i2j.sensor.models.backbones import torchvision_available

    if not torchvision_available():
        assert rows["densenet121"]["available"] is False and "torchvision" in rows["densenet121"]["error"]
    assert rows["densenet121"]["paper_test_mse"] == 0.0198
    md = (rep / "report.md").read_text()
    for needle in ("0.008", "40.0 %", "0.4 rad", "0.03–0.04", "densenet121", "occlusion", "gamma_0.2",
                   "![error histogram](error_histogram.png)", "![feature maps](feature_maps.png)",
                   "![learning curves](learning_curves.png)"):
        assert needle in md, needle
    assert on_disk["feature_maps"]["channels"] == 16  # fast's first stage


def test_cli_refuses_overlapping_train_range(data, model, tmp_path, capsys):
    from i2j.cli import main

    code = main(["evaluate", "--model", str(model.checkpoint_path), "--data", str(data.root), "--range", "30:40",
                 "--compare-augmented", "--train-range", "0:35"])
    assert code == 2
    assert "overlaps" in capsys.readouterr().err
