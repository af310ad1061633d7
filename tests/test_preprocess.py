"""The network's input settings: the intensity maps (``equalize``: ranks, auto gamma), what they
are invariant to, and that every serving path applies them as training did."""

import numpy as np
import pytest
import torch

from conftest import make_image
from i2j.perturb import perturb
from i2j.sensor import JointSensor, exported
from i2j.sensor.checkpoint import save_checkpoint
from i2j.sensor.engine import exporter_available, onnx_available
from i2j.sensor.models import build_model
from i2j.sensor.preprocess import GAMMA_MEDIAN, Preprocess, auto_gamma, rank_equalize

EQ = Preprocess(64, 48, "area", (0.25, 0.0, 1.0, 0.8), "bgr", equalize="rank")


def test_rank_equalize_gives_each_pixel_its_mid_rank():
    # one channel of 4 pixels with levels 10, 10, 50, 200: below + ties / 2 = 1, 1, 2.5, 3.5 of 4
    b = np.zeros((1, 2, 2, 3), np.uint8)
    b[0, :, :, 0] = [[10, 10], [50, 200]]
    b[0, :, :, 1] = 7  # a flat channel: every pixel ties, at the middle
    b[0, :, :, 2] = [[200, 50], [10, 10]]
    out = rank_equalize(b)
    np.testing.assert_array_equal(out[0, :, :, 0], np.rint(np.array([[1, 1], [2.5, 3.5]]) / 4 * 255))
    assert (out[0, :, :, 1] == 128).all()
    np.testing.assert_array_equal(out[0, :, :, 2], out[0, ::-1, ::-1, 0])  # channels are ranked apart
    assert rank_equalize(np.zeros((0, 4, 4, 3), np.uint8)).shape == (0, 4, 4, 3)


def test_auto_gamma_puts_each_channels_median_at_the_middle():
    b = np.zeros((1, 3, 3, 3), np.uint8)
    b[0, :, :, 0] = np.arange(9).reshape(3, 3) * 20  # median 80
    b[0, :, :, 1] = 200
    b[0, :, :, 2] = 0  # a black channel: its median held at level 1
    x = auto_gamma(b)
    assert x.dtype == np.float32 and x.shape == b.shape
    p = np.log(GAMMA_MEDIAN) / np.log(80 / 255)
    np.testing.assert_allclose(x[0, :, :, 0], (b[0, :, :, 0] / 255.0) ** p, rtol=1e-6)
    assert x[0, 1, 1, 0] == pytest.approx(GAMMA_MEDIAN) and np.allclose(x[0, :, :, 1], GAMMA_MEDIAN)
    assert (x[0, :, :, 2] == 0).all() and np.isfinite(x).all()


def test_an_increasing_intensity_map_leaves_the_equalised_input_unchanged():
    img = (make_image(1, 64, 48) // 2).astype(np.uint8)  # levels 0..127
    mapped = (2 * img.astype(np.int32) + 1).astype(np.uint8)  # strictly increasing: levels stay apart
    pre = Preprocess(64, 48, "area", None, "bgr", equalize="rank")
    np.testing.assert_array_equal(pre.array(pre.batch_uint8([img])), pre.array(pre.batch_uint8([mapped])))
    plain = Preprocess(64, 48, "area", None, "bgr")
    assert not np.array_equal(plain.array(plain.batch_uint8([img])), plain.array(plain.batch_uint8([mapped])))


@pytest.mark.parametrize("kind", ["rank", "gamma"])
def test_the_papers_gamma_changes_the_equalised_input_far_less(kind):
    # a smooth scene (gradients and a bright bar) at the photographs' size, through the crop and resize
    y, x = np.mgrid[0:330, 0:480]
    img = np.dstack([(x * 255 // 479), (y * 255 // 329), ((x + y) * 255 // 808)]).astype(np.uint8)
    img[100:140, 150:400] = 240
    for name in ("gamma_0.2", "gamma_2"):
        g = perturb(img, name, np.random.default_rng(0))
        moved = {}
        for eq in (False, True):
            pre = Preprocess(64, 48, "area", (0.25, 0.0, 1.0, 0.8), "bgr", equalize=kind if eq else "none")
            a, b = pre.array(pre.batch_uint8([img])), pre.array(pre.batch_uint8([g]))
            moved[eq] = float(np.abs(a - b).mean())
        assert moved[True] < 0.25 * moved[False], (name, moved)


@pytest.mark.parametrize("kind", ["rank", "gamma"])
def test_array_and_tensor_agree_and_the_setting_round_trips(kind):
    pre = Preprocess(64, 48, "area", (0.25, 0.0, 1.0, 0.8), "bgr", equalize=kind)
    frames = [make_image(s, 480, 330) for s in range(3)]
    b = pre.batch_uint8(frames)
    assert b.shape == (3, 48, 64, 3)  # the cache holds the image before the equalisation
    np.testing.assert_array_equal(b, Preprocess(64, 48, "area", (0.25, 0.0, 1.0, 0.8), "bgr").batch_uint8(frames))
    a = pre.array(b)
    assert a.dtype == np.float32 and a.shape == (3, 3, 48, 64) and 0 <= a.min() and a.max() <= 1
    np.testing.assert_array_equal(a, pre.tensor(b).numpy())
    assert Preprocess.from_dict(pre.to_dict()) == pre
    old = {k: v for k, v in pre.to_dict().items() if k != "equalize"}  # a checkpoint made before the option
    assert Preprocess.from_dict(old).equalize == "none"
    with pytest.raises(ValueError, match="equalize 'histogram': use one of none, rank, gamma"):
        Preprocess(64, 48, equalize="histogram")


def _ckpt(path):
    torch.manual_seed(0)
    m = build_model("fast", 2, EQ)
    d = {"arch": "fast", "preprocess": EQ.to_dict(), "joints": ["a", "b"], "state_dict": m.state_dict(),
         "calibration": {"a": {"sigma_scale": 1.0}, "b": {"sigma_scale": 1.0}}}
    return save_checkpoint(path, d), m


def test_the_sensor_serves_the_equalised_input(tmp_path):
    p, model = _ckpt(tmp_path / "eq.pt")
    s = JointSensor.load(p, engine="torch")
    frames = [make_image(s_, 480, 330) for s_ in (4, 5)]
    v, _ = s.predict(frames)
    with torch.no_grad():
        want, _ = model.eval()(EQ(frames))
    np.testing.assert_allclose(v, want.numpy().astype(np.float64), atol=1e-5)


@pytest.mark.skipif(not (onnx_available() and exporter_available()), reason="the ONNX engine needs onnxruntime and onnx")
def test_the_onnx_engine_reads_an_equalised_checkpoint_as_torch(tmp_path, monkeypatch):
    monkeypatch.setenv(exported.CACHE_ENV, str(tmp_path / "cache"))
    p, _ = _ckpt(tmp_path / "eq.pt")
    on, to = JointSensor.load(p, engine="onnx"), JointSensor.load(p, engine="torch")
    assert on.engine == "onnx" and on.preprocess.equalize == "rank"
    frames = [make_image(s_, 480, 330) for s_ in (6, 7, 8)]
    (v1, s1), (v2, s2) = on.predict(frames), to.predict(frames)
    assert np.abs(v1 - v2).max() <= 1e-5 and np.abs(s1 - s2).max() <= 1e-5
