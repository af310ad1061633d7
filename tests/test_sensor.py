"""The runtime sensor: any frame size, wrong images and wrong checkpoints refused, σ calibrated."""

import numpy as np
import pytest
import torch

from conftest import make_image
from i2j.evaluate.bench import bench_sensor
from i2j.sensor.checkpoint import load_checkpoint, save_checkpoint
from i2j.errors import CheckpointError, SensorError
from i2j.sensor.models import build_model
from i2j.sensor.preprocess import Preprocess
from i2j.sensor import JointSensor, Measurement
from i2j.learn.sigma_fit import calibrate
from rig.frame import Frame

PRE = Preprocess(64, 48, "area", (0.1, 0.0, 1.0, 0.9), "bgr")


def _ckpt(tmp_path, arch="fast", name="m.pt", pre=PRE):
    torch.manual_seed(0)
    m = build_model(arch, 2, pre)
    d = {"arch": arch, "preprocess": pre.to_dict(), "joints": ["a", "b"], "state_dict": m.state_dict(),
         "calibration": {"a": {"sigma_scale": 2.0}, "b": {"sigma_scale": 0.5}}}
    return save_checkpoint(tmp_path / name, d), m


def test_sensor_on_frames_of_any_size(tmp_path):
    p, _ = _ckpt(tmp_path)
    s = JointSensor.load(p)
    assert s.joints == ["a", "b"] and s.arch == "fast"
    for w, h in [(64, 48), (480, 330), (1080, 720), (33, 17)]:
        v, sig = s.predict([make_image(1, w, h), make_image(2, w, h)])
        assert v.shape == (2, 2) and sig.shape == (2, 2)
        assert np.isfinite(v).all() and (sig > 0).all()
    m = s.measure(Frame(make_image(3, 480, 330), 12.5, 7))
    assert isinstance(m, Measurement) and m.t == 12.5 and m.frame_index == 7
    assert set(m.q) == {"a", "b"} and m.sigma["a"] > 0 and m.latency > 0


def test_sensor_applies_the_calibration(tmp_path):
    p, model = _ckpt(tmp_path)
    img = make_image(4, 480, 330)
    plain = JointSensor.load(p, engine="torch")
    assert plain.engine == "torch"
    v1, s1 = plain.predict([img])
    with torch.inference_mode():
        _, ls = model.eval()(PRE([img]))
    assert np.allclose(s1[0], torch.exp(ls)[0].numpy() * [2.0, 0.5], rtol=1e-4)


@pytest.mark.parametrize("bad, msg", [
    (np.zeros((48, 64, 3), np.float32), "dtype float32"),
    (np.zeros((48, 64), np.uint8), "shape"),
    (np.zeros((48, 64, 4), np.uint8), "3-channel"),
    ([[1, 2, 3]], "not a numpy array"),
])
def test_wrong_images_are_refused(tmp_path, bad, msg):
    s = JointSensor.load(_ckpt(tmp_path)[0])
    with pytest.raises(SensorError, match=msg):
        s.predict([bad])
    with pytest.raises(SensorError, match="list of frames"):
        s.predict(make_image(0))


def test_wrong_checkpoints_are_refused(tmp_path):
    p, m = _ckpt(tmp_path)
    with pytest.raises(CheckpointError, match="holds a 'fast' model, not 'vgg16'"):
        load_checkpoint(p, arch="vgg16")
    (tmp_path / "garbage.pt").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="not an i2j checkpoint"):
        JointSensor.load(tmp_path / "garbage.pt")
    torch.save(m.state_dict(), tmp_path / "bare.pt")
    with pytest.raises(CheckpointError, match="bare state dict"):
        JointSensor.load(tmp_path / "bare.pt")
    d = torch.load(p, weights_only=True)
    del d["state_dict"]["head.weight"]
    torch.save(d, tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="missing, e.g. head.weight"):
        JointSensor.load(tmp_path / "missing.pt")
    d = torch.load(p, weights_only=True)
    d["arch"] = "vgg16"  # says VGG-16, holds the fast model's weights
    torch.save(d, tmp_path / "liar.pt")
    with pytest.raises(CheckpointError, match="do not fit a 'vgg16' model"):
        JointSensor.load(tmp_path / "liar.pt")
    with pytest.raises(CheckpointError, match="neither a shipped name"):
        JointSensor.load(tmp_path / "absent.pt")


def test_nan_weights_are_refused_at_load(tmp_path):
    p, m = _ckpt(tmp_path)
    d = torch.load(p, weights_only=True)
    w = d["state_dict"]["head.weight"].clone()
    w.view(-1)[3] = float("nan")
    d["state_dict"]["head.weight"] = w
    torch.save(d, tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match="NaN or infinite values \\(first: head.weight\\)"):
        JointSensor.load(tmp_path / "nan.pt")
    JointSensor.load(p)  # the same file without the NaN loads


def test_calibration_scale_makes_2sigma_hold_its_share():
    rng = np.random.default_rng(0)
    n = 4000
    sig_raw = rng.uniform(0.05, 0.2, (n, 1))
    truth = rng.normal(0, 1, (n, 1))
    values = truth + rng.normal(0, 1, (n, 1)) * 3 * sig_raw  # the network's σ is 3× too small
    cal = calibrate(values, sig_raw, truth, ["b"], cover=0.94)
    assert 2.6 < cal["b"]["sigma_scale"] < 3.4
    fresh = truth + rng.normal(0, 1, (n, 1)) * 3 * sig_raw  # new errors, same law
    inside = np.abs(fresh - truth) <= 2 * cal["b"]["sigma_scale"] * sig_raw
    assert 0.92 < inside.mean() < 0.96


def test_bench_sensor_reports_both_models():
    r = bench_sensor(quick=True)
    assert set(r["models"]) == {"fast", "fast_threads", "vgg16", "vgg16_torch"}
    f, v = r["models"]["fast"], r["models"]["vgg16"]
    assert r["engine"] == f["engine"] == v["engine"] and r["models"]["vgg16_torch"]["engine"] == "torch"
    assert 0 < f["p50_ms"] <= f["p99_ms"] and 0 < v["p50_ms"]
    assert r["speedup_vs_vgg16"] == pytest.approx(v["p50_ms"] / f["p50_ms"])
    ft, same = r["models"]["fast_threads"], r["same_threads"]
    assert ft["threads"] == v["threads"] == same["threads"] == r["threads"]
    assert same["speedup_vs_vgg16"] == pytest.approx(v["p50_ms"] / ft["p50_ms"])


def test_shipped_ccr_real_model_on_real_photographs(ccr_real):
    from rig.dataset import Dataset

    ds = Dataset(ccr_real)
    try:
        s = JointSensor.load("ccr-real")
    except CheckpointError as e:
        pytest.fail(f"the shipped ccr-real model does not load: {e}")
    assert s.joints == ["a", "b"]
    # its recipe (the ccr-real preset) trains on the newest 100 photographs only: 700-799
    assert s.checkpoint["provenance"]["recipe"]["window"] == 100
    v, sig = s.predict([ds.image(i) for i in (700, 750, 799)])
    assert v.shape == (3, 2) and np.isfinite(v).all() and (sig > 0).all()
    # trained on these photographs: it reads joint b to within a rad on them
    assert np.abs(v[:, 1] - ds.labels()[[700, 750, 799], 1]).mean() < 1.0


@pytest.mark.parametrize("cal, msg", [
    ({"sigma_bins": {"edges": [0.1, 0.2], "factor": [1.0, 2.0]}}, "sigma_bins are malformed"),
    ({"sigma_bins": {"edges": [0.2, 0.1], "factor": [1.0, 2.0, 1.0]}}, "sigma_bins are malformed"),
    ({"sigma_bins": {"edges": [0.1], "factor": [1.0, 0.0]}}, "sigma_bins are malformed"),
    ({"sigma_scale": 0.0}, "not a positive number"),
    ({"sigma_floor": float("nan")}, "not a positive number"),
])
def test_a_damaged_sigma_calibration_is_refused_at_load(tmp_path, cal, msg):
    p, _ = _ckpt(tmp_path)
    d = torch.load(p, weights_only=True)
    d["calibration"]["b"].update(cal)
    save_checkpoint(p, d)
    with pytest.raises(CheckpointError, match=msg):
        JointSensor.load(p)


def test_predict_prepared_is_predict_on_frames_prepared_elsewhere(tmp_path):
    p, _ = _ckpt(tmp_path)
    s = JointSensor.load(p)
    ims = [make_image(k, 480, 330) for k in range(3)]
    x = s.preprocess.batch_uint8(ims)  # what a worker thread prepares ahead (i2j replay)
    v, sig = s.predict_prepared(x)
    v2, sig2 = s.predict(ims)
    assert np.array_equal(v, v2) and np.array_equal(sig, sig2) and v.shape == (3, 2)
    assert s.predict_prepared(x[:0])[0].shape == (0, 2)
    with pytest.raises(SensorError, match="preprocess.batch_uint8"):
        s.predict_prepared(np.stack(ims))  # raw frames: not the network's input size
    with pytest.raises(SensorError, match="preprocess.batch_uint8"):
        s.predict_prepared(x.astype(np.float32))
