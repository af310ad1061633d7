"""The nearest-neighbour reader as a sensor: ``i2j train --arch knn``, a checkpoint JointSensor
loads (no network), readings and σ on frames, the loop, evaluate and the benchmark with it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from i2j.cli import main


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("knn") / "sim"
    assert main(["dataset", "simulate", "--out", str(out), "--n", "260", "--seed", "3"]) == 0
    return out


@pytest.fixture(scope="module")
def knn_model(sim_data, tmp_path_factory):
    path = tmp_path_factory.mktemp("knn-model") / "knn.pt"
    assert main(["train", "--arch", "knn", "--data", str(sim_data), "--out", str(path), "--train-range", "0:220",
                 "--no-progress", "--json"]) == 0
    return path


def test_a_knn_checkpoint_loads_without_a_network_and_reads_frames(knn_model, sim_data):
    from i2j.sensor import JointSensor
    from i2j.sensor.checkpoint import read_checkpoint
    from rig.dataset import Dataset

    d = read_checkpoint(knn_model)
    assert d["arch"] == "knn" and d["state_dict"] == {} and d["knn"]["bank"].shape[0] == 100
    assert "forward errors" in d["calibration"]["b"]["on"]
    s = JointSensor.load(knn_model)
    assert s.model is None and s.arch == "knn" and s.joints == ["a", "b"]
    ds = Dataset(sim_data)
    test = list(range(220, 260))
    v, sig = s.predict([ds.image(i) for i in test])
    y = ds.labels()[test]
    assert v.shape == sig.shape == (40, 2) and (sig > 0).all()
    # it reads the joints far better than their mean over the bank would
    for j in range(2):
        err = np.abs(v[:, j] - y[:, j]).mean()
        assert err < 0.5 * np.abs(y[:, j] - ds.labels()[120:220, j].mean()).mean()
    # the value is the mean of the 3 nearest labels in the bank, σ from their spread, calibrated
    bank_labels = np.asarray(d["knn"]["labels"])
    assert all(bank_labels[:, 1].min() - 1e-9 <= x <= bank_labels[:, 1].max() + 1e-9 for x in v[:, 1])
    # frames prepared elsewhere (replay's path) read the same, but for a grey level's rounding
    vp, _ = s.predict_prepared(s.preprocess.batch_uint8([ds.image(i) for i in test]))
    assert np.median(np.abs(vp - v)) == 0.0
    m = s.measure(type("F", (), {"image": ds.image(230), "t": 1.5, "index": 7})())
    assert m.t == 1.5 and set(m.q) == {"a", "b"} and m.sigma["b"] > 0


def mock_no_onnx_package() -> bool:
    """Mock of ``i2j.sensor.engine.exporter_available``: the onnx package is missing here."""
    return False


def mock_no_onnxruntime() -> bool:
    """Mock of ``i2j.sensor.engine.onnx_available``: onnxruntime does not import here."""
    return False


def test_a_knn_checkpoint_loads_whatever_the_engine_where_a_network_is_refused(knn_model, tmp_path, monkeypatch):
    from i2j.errors import SensorError
    from i2j.sensor import JointSensor, engine, exported

    monkeypatch.setenv(exported.CACHE_ENV, str(tmp_path / "cache"))  # no exported form of the network cached
    monkeypatch.setattr(engine, "exporter_available", mock_no_onnx_package)
    s = JointSensor.load(knn_model, engine="onnx")
    assert s.knn is not None and s.engine == "numpy"
    with pytest.raises(SensorError, match="onnx package"):  # a network needs the export the engine asks for
        JointSensor.load("sim", engine="onnx")
    monkeypatch.setattr(engine, "onnx_available", mock_no_onnxruntime)
    assert JointSensor.load(knn_model, engine="onnx").engine == "numpy"
    with pytest.raises(SensorError, match="needs onnxruntime"):
        JointSensor.load("sim", engine="onnx")

    def mock_torch_load_fails(*a, **k):
        """Mock of ``JointSensor._load_torch``: the fallback cannot read the checkpoint either."""
        raise RuntimeError("mock: torch cannot read it")

    monkeypatch.setattr(JointSensor, "_load_torch", classmethod(lambda cls, *a, **k: mock_torch_load_fails()))
    with pytest.raises(SensorError, match="needs onnxruntime"):  # the engine's line, not the fallback's failure
        JointSensor.load("sim", engine="onnx")


def test_a_damaged_knn_bank_is_refused(knn_model, tmp_path):
    import torch

    from i2j.errors import CheckpointError
    from i2j.sensor import JointSensor
    from i2j.sensor.checkpoint import read_checkpoint, save_checkpoint

    d = read_checkpoint(knn_model)
    d["knn"]["labels"] = d["knn"]["labels"][:, :1]
    save_checkpoint(tmp_path / "bad.pt", d)
    with pytest.raises(CheckpointError, match="nearest-neighbour bank does not fit"):
        JointSensor.load(tmp_path / "bad.pt")
    d["knn"] = {"bank": torch.zeros(3)}
    save_checkpoint(tmp_path / "bad2.pt", d)
    assert main(["evaluate", "--model", str(tmp_path / "bad2.pt"), "--data", str(tmp_path)]) == 2


def test_evaluate_bench_and_servo_take_a_knn_model(knn_model, sim_data, capsys):
    assert main(["evaluate", "--model", str(knn_model), "--data", str(sim_data), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["count"] == 260 and ev["joints"]["b"]["mae"] < 1.0
    assert main(["bench", "sensor", "--quick", "--model", str(knn_model), "--json"]) in (0, 1)
    b = json.loads(capsys.readouterr().out)
    assert b["models"]["fast"]["arch"] == "knn" and b["models"]["fast"]["p50_ms"] > 0
    code = main(["servo", "--rig", "sim", "--model", str(knn_model), "--target", "b=-1.0", "--timeout", "4", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code in (0, 1) and out["frames"] > 10
    assert np.isfinite(out["joints"]["b"]["final"])


def test_the_backtest_command_gives_the_recipe_beside_the_baseline(sim_data, tmp_path, capsys):
    rep = tmp_path / "rep"
    assert main(["backtest", "--data", str(sim_data), "--origins", "120,180", "--horizon", "40", "--preset", "knn",
                 "--perturb", "occlusion", "--report", str(rep), "--no-progress", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["origins"] == [120, 180] and s["recipe"] == "knn" and "baseline" in s["baseline"]
    b = s["joints"]["b"]
    assert [r["test"] for r in b["per_origin"]] == [[120, 160], [180, 220]]
    for r, base in zip(b["per_origin"], b["baseline_per_origin"]):
        assert r["ratio"] == pytest.approx(r["mae"] / base["mae"]) and set(r) >= {"median", "lt_0.05", "cover_2s"}
    assert b["mean"]["mae"] == pytest.approx(np.mean([r["mae"] for r in b["per_origin"]]))
    assert set(b["perturbed"]) == {"occlusion"} and "robust" in s["targets"]
    assert {p.name for p in rep.iterdir()} == {"backtest.md", "backtest.json", "backtest.png"}
    md = (rep / "backtest.md").read_text()
    assert "| knn | 120 | 120–159 |" in md and "baseline" in md and "| occlusion |" in md
    assert main(["backtest", "--data", str(sim_data), "--origins", "260", "--no-progress"]) == 2  # nothing after it to score


def test_input_and_crop_set_the_knn_thumbnail_and_equalize_is_refused(sim_data, tmp_path, capsys):
    from i2j.sensor.checkpoint import read_checkpoint

    path = tmp_path / "knn-small.pt"
    assert main(["train", "--preset", "knn-trim", "--data", str(sim_data), "--out", str(path), "--train-range",
                 "0:220", "--input", "16x12", "--crop", "0,0.1,0.9,1", "--no-progress", "--json"]) == 0
    d = read_checkpoint(path)
    assert (d["preprocess"]["width"], d["preprocess"]["height"]) == (16, 12)
    assert d["preprocess"]["crop"] == [0.0, 0.1, 0.9, 1.0]
    assert d["config"]["knn"]["trim"] == 0.1  # the preset's own options kept
    assert d["knn"]["bank"].shape[-1] == 16 * 12
    capsys.readouterr()
    assert main(["train", "--arch", "knn", "--data", str(sim_data), "--out", str(tmp_path / "x.pt"),
                 "--equalize", "rank", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--equalize" in err and "Traceback" not in err and not (tmp_path / "x.pt").exists()
