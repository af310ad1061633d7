"""Training: real small runs that must learn, resume exactly, repeat under a seed, and run under DDP."""

import json
import os
import socket
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from i2j.sensor.checkpoint import load_checkpoint
from i2j.cli import main
from i2j.errors import CheckpointError, TrainError
from i2j.sensor import JointSensor
from i2j.learn.data import parse_range
from i2j.learn.train import PRESETS, TrainConfig, recency_weights, train
from net_helpers import make_bar_dataset
from rig.dataset import Dataset

SMALL = dict(input={"width": 64, "height": 48, "interpolation": "area", "crop": None, "color": "bgr",
                    "mean": None, "std": None},
             batch_size=8, lr=3e-3, lr_finetune=1e-3, augment=[], threads=1,
             model_options={"widths": [8, 16, 16, 16], "hidden": 32})


@pytest.fixture(scope="module")
def bars(tmp_path_factory):
    return Dataset(make_bar_dataset(tmp_path_factory.mktemp("bars") / "ds", n=32))


def test_small_training_lowers_the_loss_and_writes_everything(bars, tmp_path):
    cfg = TrainConfig.from_preset("default", epochs=20, seed=0, jitter=0.0, **SMALL)
    out = tmp_path / "m.pt"
    res = train(bars, range(24), range(24, 32), cfg, out, progress=False)
    h = res.history
    assert len(h) == 20 and {"epoch", "stage", "train_loss", "val_mae"} <= set(h[0])
    assert [e["stage"] for e in h][-1] == "finetune" and h[0]["stage"] == "train"
    assert np.mean([e["train_loss"] for e in h[-3:]]) < 0.5 * np.mean([e["train_loss"] for e in h[:2]])
    assert h[-1]["val_mae"] < h[0]["val_mae"]
    assert out.is_file() and out.with_suffix(".curves.csv").is_file() and out.with_suffix(".curves.png").is_file()
    model, d = load_checkpoint(out)
    assert d["arch"] == "fast" and d["joints"] == ["a", "b"]
    assert d["provenance"]["train_range"] == "0:24" and d["provenance"]["val_range"] == "24:32"
    assert set(d["calibration"]) == {"a", "b"} and d["calibration"]["b"]["sigma_scale"] > 0
    v, s = res.sensor.predict([bars.image(i) for i in range(24, 32)])
    assert v.shape == (8, 2) and (s > 0).all()


def test_training_is_deterministic_and_resumes_exactly(bars, tmp_path):
    cfg = TrainConfig.from_preset("default", epochs=4, seed=3, **SMALL)
    a = train(bars, range(24), None, cfg, tmp_path / "a.pt", progress=False)
    b = train(bars, range(24), None, cfg, tmp_path / "b.pt", progress=False)
    # interrupted after 2 epochs, then resumed
    part = train(bars, range(24), None, cfg, tmp_path / "c.pt", progress=False, stop_after=2)
    assert part.sensor is None and len(part.history) == 2
    c = train(bars, range(24), None, cfg, tmp_path / "c.pt", progress=False, resume=True)
    sa, sb, sc = (load_checkpoint(tmp_path / f"{n}.pt")[1]["state_dict"] for n in "abc")
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
        assert torch.equal(sa[k], sc[k]), k
    assert [e["train_loss"] for e in c.history] == [e["train_loss"] for e in a.history]


def test_resume_refuses_a_checkpoint_trained_with_other_inputs(bars, tmp_path):
    cfg = TrainConfig.from_preset("default", epochs=4, seed=3, **SMALL)
    train(bars, range(24), None, cfg, tmp_path / "r.pt", progress=False, stop_after=1)
    with pytest.raises(CheckpointError, match="unfinished training"):  # σ not calibrated yet
        JointSensor.load(tmp_path / "r.pt")
    crop = dict(SMALL["input"], crop=[0.0, 0.0, 0.5, 1.0])  # same size, another region of the frame
    other = TrainConfig.from_preset("default", epochs=4, seed=3, **dict(SMALL, input=crop))
    with pytest.raises(TrainError, match="input settings"):
        train(bars, range(24), None, other, tmp_path / "r.pt", progress=False, resume=True)


def test_forward_split_measures_the_drift_and_calibrates_on_it(tmp_path):
    ds = Dataset(make_bar_dataset(tmp_path / "drift", n=60, seed=2, drift=0.8))
    cfg = TrainConfig.from_preset("default", epochs=20, seed=0, jitter=0.0, recency_halflife=None,
                                  forward_block=20, **SMALL)
    res = train(ds, range(60), None, cfg, tmp_path / "f.pt", progress=False)
    cal = res.calibration["b"]
    assert cal["on"].startswith("forward split") and cal["n"] == 20
    assert cal["drift_gain"] > 1.05  # the newest samples mean more angle for the same picture
    _, d = load_checkpoint(tmp_path / "f.pt")
    assert d["provenance"]["forward_block"] == "40:60"


def _forward_setup(tmp_path, method, n=60, epochs=8):
    from i2j.learn.data import load_inputs

    ds = Dataset(make_bar_dataset(tmp_path / "drift", n=n, seed=2, drift=0.8))
    cfg = TrainConfig.from_preset("default", epochs=epochs, seed=0, jitter=0.0, recency_halflife=None,
                                  forward_block=20, forward_sigma=method, **SMALL)
    X = load_inputs(ds, range(n), cfg.preprocess())
    return ds, cfg, X, ds.labels()


def test_forward_sigma_serves_what_was_calibrated_with_the_drift_gain_counted_once(tmp_path):
    from i2j.learn.train import _forward_predict, predict_arrays

    ds, cfg, X, Y = _forward_setup(tmp_path, "in-sample")
    res = train(ds, range(60), None, cfg, None, progress=False)
    c = res.calibration["b"]
    a, k, s = c["drift_offset"], c["drift_gain"], c["sigma_scale"]
    assert k > 1.05 and c["sigma_method"] == "in-sample"
    # the forward model (trained on 0:40, the same seed) on the forward block 40:60
    vf, sf = _forward_predict(cfg.preprocess(), X, Y, cfg, ["a", "b"], 40, slice(40, 60), False)
    z = np.abs(Y[40:, 1] - (a + k * vf[:, 1])) / (k * sf[:, 1])
    assert s == pytest.approx(np.quantile(z, 0.94) / 2, rel=1e-9)  # σ of the corrected reading: k·σ_net
    assert np.mean(z <= 2 * s) == c["cover_2s"]
    # end to end: the served σ is k·σ_net·scale of the uncorrected final model — k once, not twice
    base = train(ds, range(60), None, replace(cfg, forward_block=0), None, progress=False)
    v0, s0 = predict_arrays(base.sensor.model, cfg.preprocess(), X[40:])
    v, sig = res.sensor.predict_prepared(X[40:])
    assert v[:, 1] == pytest.approx(a + k * v0[:, 1], rel=1e-4, abs=1e-5)
    floor = c["sigma_floor"]
    assert sig[:, 1] == pytest.approx(np.maximum(k * s0[:, 1] * s, floor), rel=1e-4)


def test_forward_correction_sides_serves_an_offset_each_side_and_sigma_without_a_gain(tmp_path):
    from i2j.learn.drift import apply_sides, fit_sides
    from i2j.learn.train import _forward_predict, predict_arrays

    ds, cfg, X, Y = _forward_setup(tmp_path, "next")
    cfg = replace(cfg, forward_correction="sides")
    res = train(ds, range(60), None, cfg, None, progress=False)
    c = res.calibration["b"]
    assert c["drift_correction"] == "sides" and "drift_gain" not in c and c["sigma_method"] == "next"
    pre = cfg.preprocess()
    vf, sf = _forward_predict(pre, X, Y, cfg, ["a", "b"], 40, slice(40, 60), False)
    fit = fit_sides(vf[:, 1], Y[40:, 1], prior=1.0, min_side=3)  # the newest block's own sides are served
    assert c["value_map"] == {"x": pytest.approx(fit["x"]), "y": pytest.approx(fit["y"])}
    assert (c["drift_below"], c["drift_above"]) == pytest.approx((fit["below"], fit["above"]))
    # σ: the block before's sides judged on the newest block, σ_net not stretched (offsets only)
    vp, _ = _forward_predict(pre, X, Y, cfg, ["a", "b"], 20, slice(20, 40), False)
    prev = fit_sides(vp[:, 1], Y[20:40, 1], prior=1.0, min_side=3)
    assert (c["prev_drift_below"], c["prev_drift_above"]) == pytest.approx((prev["below"], prev["above"]))
    z = np.abs(Y[40:, 1] - apply_sides(vf[:, 1], prev)) / sf[:, 1]
    assert c["sigma_scale"] == pytest.approx(np.quantile(z, 0.94) / 2, rel=1e-9)
    # end to end: the sensor serves the uncorrected final model's reading through the sides map
    base = train(ds, range(60), None, replace(cfg, forward_block=0), None, progress=False)
    v0, s0 = predict_arrays(base.sensor.model, pre, X[40:])
    v, sig = res.sensor.predict_prepared(X[40:])
    assert v[:, 1] == pytest.approx(apply_sides(v0[:, 1], fit), rel=1e-4, abs=1e-5)
    assert sig[:, 1] == pytest.approx(np.maximum(s0[:, 1] * c["sigma_scale"], c["sigma_floor"]), rel=1e-4)
    with pytest.raises(TrainError, match="forward_correction"):
        train(ds, range(60), None, replace(cfg, forward_correction="spline"), None, progress=False)


def test_forward_sigma_next_judges_the_line_of_the_block_before_on_the_newest_block(tmp_path):
    from i2j.learn.train import _drift_line, _forward_predict

    ds, cfg, X, Y = _forward_setup(tmp_path, "next")
    res = train(ds, range(60), None, cfg, None, progress=False)
    c = res.calibration["b"]
    assert c["sigma_method"] == "next" and c["prev_block"] == "20:40" and "out of sample" in c["on"]
    assert set(c["sigma_scale_by_method"]) == {"next", "cross", "in-sample"}
    assert c["sigma_scale_by_method"]["next"] == c["sigma_scale"]
    pre = cfg.preprocess()
    vp, _ = _forward_predict(pre, X, Y, cfg, ["a", "b"], 20, slice(20, 40), False)
    ap, kp = _drift_line(vp[:, 1], Y[20:40, 1])
    assert (c["prev_drift_offset"], c["prev_drift_gain"]) == pytest.approx((ap, kp))
    vf, sf = _forward_predict(pre, X, Y, cfg, ["a", "b"], 40, slice(40, 60), False)
    z = np.abs(Y[40:, 1] - (ap + kp * vf[:, 1])) / (kp * sf[:, 1])
    assert c["sigma_scale"] == pytest.approx(np.quantile(z, 0.94) / 2, rel=1e-9)
    # the line served is still the newest block's own
    assert (c["drift_offset"], c["drift_gain"]) == pytest.approx(_drift_line(vf[:, 1], Y[40:, 1]))
    assert c["mae"] == pytest.approx(np.mean(np.abs(Y[40:, 1] - ap - kp * vf[:, 1])))


def test_forward_sigma_next_without_three_blocks_cross_fits_and_says_so(tmp_path):
    ds, cfg, X, Y = _forward_setup(tmp_path, "next", n=50, epochs=4)
    with pytest.warns(UserWarning, match="needs 3 forward blocks of 20 training samples, there are 50"):
        res = train(ds, range(50), None, cfg, None, progress=False)
    assert res.calibration["b"]["sigma_method"] == "cross" and "cross-fitted" in res.calibration["b"]["on"]
    with pytest.raises(TrainError, match="forward_sigma 'both'"):
        train(ds, range(50), None, replace(cfg, forward_sigma="both"), None, progress=False)


def _flat_a_dataset(root, n=60, flat_from=40, a_flat=0.3, seed=4):
    """Joint a uniform in [-1, 1] rad, then held at ``a_flat`` from sample ``flat_from`` on (as the
    real photographs hold a constant over their newest blocks); joint b uniform throughout."""
    from net_helpers import bar_image
    from rig.dataset import DatasetWriter

    rng = np.random.default_rng(seed)
    with DatasetWriter(root, ["a", "b"], {"rig": "synthetic bars, a flat at the end"}, fsync=False) as wr:
        for i in range(n):
            qa, qb = rng.uniform(-1, 1, 2)
            qa = a_flat if i >= flat_from else qa
            wr.append(bar_image(qa, qb, 64, 48, seed * 1000 + i), {"a": qa, "b": qb}, t=i * 0.1)
    return Dataset(root)


def test_a_joint_constant_in_the_forward_block_gets_no_drift_line_and_its_sigma_does_not_collapse(tmp_path):
    ds = _flat_a_dataset(tmp_path / "flat")
    cfg = TrainConfig.from_preset("default", epochs=20, seed=0, jitter=0.0, recency_halflife=None,
                                  forward_block=20, **SMALL)
    with pytest.warns(UserWarning, match="joint a: its labels barely vary in the forward block 40:60"):
        res = train(ds, range(60), None, cfg, tmp_path / "f.pt", progress=False)
    cal = res.calibration
    # a constant block says nothing about a's gain: identity, and σ from residuals that vary
    assert cal["a"]["drift_gain"] == 1.0 and cal["a"]["forward_flat"] is True
    assert cal["a"]["on"].startswith("training residuals")
    assert cal["b"]["on"].startswith("forward split") and "forward_flat" not in cal["b"]
    _, d = load_checkpoint(tmp_path / "f.pt")
    assert any("joint a" in w for w in d["provenance"]["warnings"])
    # σ of a on the samples where a varies: never below the floor, and it covers the errors
    v, s = res.sensor.predict([ds.image(i) for i in range(40)])
    err = np.abs(v[:, 0] - ds.labels()[:40, 0])
    floor = d["calibration"]["a"]["sigma_floor"]
    assert floor >= 1e-3 and (s[:, 0] >= floor - 1e-12).all()
    assert np.mean(err <= 2 * s[:, 0]) >= 0.8, (np.mean(err <= 2 * s[:, 0]), np.median(s[:, 0]), np.median(err))


def test_a_flat_validation_set_does_not_calibrate_sigma(tmp_path):
    ds = _flat_a_dataset(tmp_path / "flatval")
    cfg = TrainConfig.from_preset("default", epochs=8, seed=0, jitter=0.0, recency_halflife=None, **SMALL)
    with pytest.warns(UserWarning, match="joint a: its labels barely vary in the validation set 40:60"):
        res = train(ds, range(40), range(40, 60), cfg, None, progress=False)
    assert res.calibration["a"]["val_flat"] is True and res.calibration["a"]["on"].startswith("training residuals")
    assert res.calibration["b"]["on"] == "validation 40:60"


def test_the_cover_scale_rule_is_half_the_cover_quantile_and_every_sigma_fit_gives_it():
    from i2j.learn.adapt import _adapted_scale
    from i2j.learn.knn_fit import fit_sigma
    from i2j.learn.sigma_fit import SCALE_MIN, calibrate, cover_scale

    z = np.arange(11.0)  # its 0.9 quantile is 9: 2σ holds 90 % at the scale 4.5
    assert cover_scale(z, 0.9) == 4.5 and isinstance(cover_scale(z, 0.9), float)
    assert cover_scale(np.full(5, 1e-6), 0.9) == SCALE_MIN
    np.testing.assert_array_equal(cover_scale(np.stack([z, 2 * z], 1), 0.9, axis=0), [4.5, 9.0])
    # the fits give the rule's value bit for bit as each wrote it before it was one function (a
    # shipped checkpoint retrained must not move)
    rng = np.random.default_rng(2)
    pred, raw = rng.normal(0, 1, 200), rng.uniform(0.1, 0.3, 200)
    truth = pred + rng.normal(0, 0.2, 200)
    zz = np.abs(truth - pred) / raw
    assert calibrate(pred[:, None], raw[:, None], truth[:, None], ["b"], cover=0.94)["b"]["sigma_scale"] == \
        float(np.quantile(zz, 0.94) / 2.0)
    a = np.abs(truth - pred)
    assert fit_sigma(truth - pred, raw, 0.95)[0] == float(np.quantile(a / (2.0 * np.sqrt(raw ** 2 + np.median(a) ** 2)), 0.95))
    assert _adapted_scale(a, raw, pred, None, None, 0.9) == float(np.quantile(zz, 0.9) / 2.0)
    assert _adapted_scale(a, raw, pred, None, 50.0, 0.9) == 50.0  # adaptation never narrows σ


def test_sigma_bands_widen_sigma_where_the_reading_is_ambiguous_and_narrow_it_elsewhere(bars, tmp_path):
    from i2j.sensor import JointSensor
    from i2j.learn.sigma_fit import calibrate

    rng = np.random.default_rng(0)
    # a joint read well (error σ 0.05) except where the prediction sits near 0.5 (a "slack zone":
    # error σ 0.5), with a network σ that does not tell the two apart
    pred = rng.uniform(-3, 3, 800)
    bad = np.abs(pred - 0.5) < 0.75
    truth = pred + rng.normal(0, 1, 800) * np.where(bad, 0.5, 0.05)
    raw = np.full(800, 0.2)
    one = calibrate(pred[:400, None], raw[:400, None], truth[:400, None], ["b"])["b"]
    banded = calibrate(pred[:400, None], raw[:400, None], truth[:400, None], ["b"], bins=8)["b"]
    assert "sigma_bins" not in one and len(banded["sigma_bins"]["factor"]) == 8
    # out of sample (the other 400): a single scale over-covers the good stretch; bands are honest on both
    def sig(c, v):
        f = np.asarray(c["sigma_bins"]["factor"])[np.searchsorted(c["sigma_bins"]["edges"], v)] if "sigma_bins" in c else 1.0
        return raw[400:] * c["sigma_scale"] * f
    e = np.abs(truth[400:] - pred[400:])
    good = ~bad[400:]
    assert np.mean(e[good] <= 2 * sig(one, pred[400:])[good]) > 0.99
    cov_good = np.mean(e[good] <= 2 * sig(banded, pred[400:])[good])
    cov_bad = np.mean(e[~good] <= 2 * sig(banded, pred[400:])[~good])
    assert 0.85 < cov_good < 0.99 and cov_bad > 0.8, (cov_good, cov_bad)
    assert np.median(sig(banded, pred[400:])[good]) < 0.5 * np.median(sig(one, pred[400:])[good])
    # JointSensor applies the bands of a checkpoint
    cfg = TrainConfig.from_preset("default", epochs=2, seed=0, **SMALL)
    res = train(bars, range(24), range(24, 32), cfg, tmp_path / "m.pt", progress=False)
    _, d = load_checkpoint(tmp_path / "m.pt")
    imgs = [bars.image(i) for i in range(8)]
    v0, s0 = JointSensor.from_checkpoint(d).predict(imgs)
    d["calibration"]["b"]["sigma_bins"] = {"edges": [float(np.median(v0[:, 1]))], "factor": [1.0, 3.0]}
    v1, s1 = JointSensor.from_checkpoint(d).predict(imgs)
    hi = v0[:, 1] > np.median(v0[:, 1])
    assert np.allclose(v0, v1) and np.allclose(s1[~hi, 1], s0[~hi, 1]) and np.allclose(s1[hi, 1], 3 * s0[hi, 1])
    assert np.allclose(s1[:, 0], s0[:, 0])


def test_presets_and_bad_input(bars, tmp_path):
    p = TrainConfig.from_preset("paper")
    assert (p.arch, p.epochs, p.batch_size, p.optimizer) == ("vgg16", 150, 16, "adam")
    assert p.lr_finetune < p.lr and p.augment == [] and p.recency_halflife is None
    with pytest.raises(TrainError, match="unknown preset"):
        TrainConfig.from_preset("fancy")
    with pytest.raises(TrainError, match="START:STOP"):
        parse_range("12", 30)
    with pytest.raises(TrainError, match="outside"):
        parse_range("0:99", 30)
    assert parse_range("-5:", 30) == list(range(25, 30))
    with pytest.raises(TrainError, match="--arch vgg16"):
        train(bars, range(8), None, TrainConfig.from_preset("default", epochs=1, weights="x.pth", **SMALL), None,
              progress=False)
    w = recency_weights(300, 100)
    assert w[-1] == 1.0 and abs(w[-101] - 0.5) < 1e-12


def test_init_starts_from_a_checkpoints_weights_and_refuses_one_that_does_not_fit(bars, tmp_path, monkeypatch):
    import i2j.learn.train as train_module

    pre = tmp_path / "pre.pt"
    train(bars, range(24), None, TrainConfig.from_preset("default", epochs=20, seed=0, jitter=0.0, **SMALL), pre,
          progress=False)
    cfg = TrainConfig.from_preset("default", epochs=2, seed=5, jitter=0.0, **SMALL)
    scratch = train(bars, range(24, 32), None, cfg, None, progress=False)
    warm = train(bars, range(24, 32), None, replace(cfg, init=str(pre)), tmp_path / "warm.pt", progress=False)
    # the pre-trained weights already read these bars: the first epoch starts far lower
    assert warm.history[0]["train_loss"] < 0.5 * scratch.history[0]["train_loss"]
    d = load_checkpoint(tmp_path / "warm.pt")[1]
    assert d["config"]["init"] == str(pre) and d["provenance"]["init"]["train_range"] == "0:24"
    assert d["provenance"]["init"]["checkpoint"] == "pre.pt" and d["provenance"]["init"]["dataset_name"] == bars.root.name
    # zero epochs: the very weights of the checkpoint (the output map refitted to these labels);
    # the --init file is read once (its weights and its provenance from the same read)
    reads = []
    real_read = train_module.read_checkpoint
    monkeypatch.setattr(train_module, "read_checkpoint", lambda path: reads.append(str(path)) or real_read(path))
    same = train(bars, range(24, 32), None, replace(cfg, init=str(pre), epochs=0), tmp_path / "same.pt",
                 progress=False)
    assert reads == [str(pre)]
    monkeypatch.undo()
    w0, w1 = load_checkpoint(pre)[1]["state_dict"], load_checkpoint(tmp_path / "same.pt")[1]["state_dict"]
    assert same.history == [] and all(torch.equal(w0[k], w1[k]) for k in w0 if not k.startswith("out_"))
    other_input = dict(SMALL, input=dict(SMALL["input"], width=32, height=32))
    with pytest.raises(TrainError, match="input size"):
        train(bars, range(8), None, TrainConfig.from_preset("default", epochs=1, init=str(pre), **other_input),
              None, progress=False)
    other_net = dict(SMALL, model_options={"widths": [8, 8, 8, 8], "hidden": 16})
    with pytest.raises(TrainError, match="model options"):
        train(bars, range(8), None, TrainConfig.from_preset("default", epochs=1, init=str(pre), **other_net),
              None, progress=False)
    with pytest.raises(TrainError, match="--init and --resume"):
        train(bars, range(8), None, replace(cfg, init=str(pre)), pre, progress=False, resume=True)
    with pytest.raises(TrainError, match="neither a shipped name"):
        train(bars, range(8), None, replace(cfg, init=str(tmp_path / "none.pt")), None, progress=False)


def test_a_diverged_training_is_one_clear_error(bars):
    cfg = TrainConfig.from_preset("default", epochs=2, seed=0, jitter=0.0, **dict(SMALL, lr=1e12, lr_finetune=1e12))
    with pytest.raises(TrainError, match="diverged"):
        train(bars, range(16), None, cfg, None, progress=False)


def test_cli_train_init_and_its_bad_input(bars, tmp_path, capsys):
    pre = tmp_path / "pre.pt"
    args = ["train", "--data", str(bars.root), "--epochs", "1", "--train-range", "0:16", "--input", "64x48",
            "--augment", "none", "--threads", "1", "--no-progress", "--json"]
    assert main(args + ["--out", str(pre)]) == 0
    capsys.readouterr()
    assert main(args + ["--out", str(tmp_path / "ft.pt"), "--init", str(pre)]) == 0
    capsys.readouterr()
    assert load_checkpoint(tmp_path / "ft.pt")[1]["provenance"]["init"]["checkpoint"] == "pre.pt"
    assert main(args + ["--out", str(tmp_path / "x.pt"), "--init", str(pre), "--input", "32x32"]) == 2
    err = capsys.readouterr().err
    assert "--init" in err and "input size" in err and "Traceback" not in err
    assert main(["train", "--data", str(bars.root), "--out", str(tmp_path / "y.pt"), "--preset", "knn", "--init",
                 str(pre), "--no-progress"]) == 2
    assert "nearest-neighbour" in capsys.readouterr().err


def test_paper_preset_vgg16_trains_a_step(bars, tmp_path):
    cfg = TrainConfig.from_preset("paper", epochs=2, batch_size=4, threads=1,
                                  input={"width": 32, "height": 32, "interpolation": "nearest", "crop": None,
                                         "color": "rgb", "mean": None, "std": None})
    res = train(bars, range(8), range(8, 12), cfg, None, progress=False)
    assert [e["stage"] for e in res.history] == ["train", "finetune"]
    assert np.isfinite(res.history[-1]["val_mae"])


def test_cli_train(bars, tmp_path, capsys):
    out = tmp_path / "cli.pt"
    rc = main(["train", "--data", str(bars.root), "--out", str(out), "--epochs", "2", "--train-range", "0:24",
               "--val-range", "24:32", "--input", "64x48", "--augment", "none", "--threads", "1", "--no-progress",
               "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["epochs"] == 2 and set(summary["joints"]) == {"a", "b"}
    assert load_checkpoint(out)[1]["preprocess"]["width"] == 64
    # the sim model's options from the command line: no dropout, a value map on the validation set
    out2 = tmp_path / "cli2.pt"
    bars64 = make_bar_dataset(tmp_path / "b64", n=64)
    rc = main(["train", "--data", str(bars64), "--out", str(out2), "--epochs", "2", "--train-range", "0:40",
               "--val-range", "40:64", "--input", "64x48", "--augment", "none", "--threads", "1", "--no-progress",
               "--dropout", "0", "--value-map", "4", "--json"])
    assert rc == 0
    capsys.readouterr()
    d = load_checkpoint(out2)[1]
    assert d["model_options"]["dropout"] == 0.0 and "value_map" in d["calibration"]["b"]
    assert main(["train", "--data", str(bars64), "--out", str(tmp_path / "x.pt"), "--epochs", "1",
                 "--dropout", "1.5", "--no-progress"]) == 2
    assert "--dropout" in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_gloo_processes(bars, tmp_path):
    out = tmp_path / "ddp.pt"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "-m", "i2j", "train", "--data", str(bars.root), "--out", str(out),
           "--epochs", "16", "--train-range", "0:24", "--val-range", "24:32", "--input", "64x48", "--batch-size", "8",
           "--augment", "none", "--threads", "1", "--no-progress", "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = [json.loads(l) for l in r.stdout.splitlines() if l.startswith("{")]
    assert len(lines) == 2 and all(l["epochs"] == 16 for l in lines)  # both ranks ran the whole run
    # gradients were averaged: both ranks end with the same weights, hence the same validation figures
    assert lines[0]["joints"] == lines[1]["joints"]
    _, d = load_checkpoint(out)
    h = d["history"]
    assert len(h) == 16 and np.mean([e["train_loss"] for e in h[-3:]]) < np.mean([e["train_loss"] for e in h[:3]])


def test_transfer_stage_keeps_the_imagenet_convolutions_frozen(bars, tmp_path):
    from test_models import TORCHVISION_VGG16_BLOCKS_1_4, _fake_torchvision_file

    sd = _fake_torchvision_file(tmp_path / "vgg16.pth", TORCHVISION_VGG16_BLOCKS_1_4)
    cfg = TrainConfig.from_preset("paper", epochs=2, batch_size=4, threads=1, weights=str(tmp_path / "vgg16.pth"),
                                  input={"width": 32, "height": 32, "interpolation": "nearest", "crop": None,
                                         "color": "rgb", "mean": None, "std": None})
    part = train(bars, range(8), None, cfg, tmp_path / "v.pt", progress=False, stop_after=1)
    assert [e["stage"] for e in part.history] == ["transfer"]
    after_transfer = load_checkpoint(tmp_path / "v.pt")[1]["state_dict"]
    assert torch.equal(after_transfer["features.0.weight"], sd["features.0.weight"])
    assert not torch.equal(after_transfer["head.weight"], torch.zeros_like(after_transfer["head.weight"]))
    done = train(bars, range(8), None, cfg, tmp_path / "v.pt", progress=False, resume=True)
    assert [e["stage"] for e in done.history] == ["transfer", "finetune"]
    final = load_checkpoint(tmp_path / "v.pt")[1]["state_dict"]
    assert not torch.equal(final["features.0.weight"], sd["features.0.weight"])  # fine-tuning moved them


def test_ensemble_trains_members_apart_and_refuses_resume(bars, tmp_path):
    opts = dict(SMALL, model_options=dict(SMALL["model_options"], members=2))
    cfg = TrainConfig.from_preset("default", arch="fast_ensemble", epochs=6, seed=0, jitter=0.0, **opts)
    res = train(bars, range(24), range(24, 32), cfg, tmp_path / "e.pt", progress=False)
    assert [e["member"] for e in res.history] == [0] * 6 + [1] * 6
    m, d = load_checkpoint(tmp_path / "e.pt")
    assert d["arch"] == "fast_ensemble"
    a, b = (list(mem.parameters())[0] for mem in m.members)
    assert not torch.equal(a, b)  # seeded apart
    v, s = res.sensor.predict([bars.image(i) for i in range(24, 28)])
    assert np.isfinite(v).all() and (s > 0).all()
    with pytest.raises(TrainError, match="single models"):
        train(bars, range(24), None, cfg, tmp_path / "e.pt", progress=False, resume=True)


def test_beta_nll_turns_down_samples_with_a_large_sigma_and_trains(bars, tmp_path):
    from i2j.learn.train import value_sigma_loss

    err = torch.tensor([[0.5], [0.5]], requires_grad=True)
    ls = torch.log(torch.tensor([[0.1], [1.0]]))  # sample 0 sure (σ 0.1), sample 1 unsure (σ 1)
    for loss, ratio in (("mse", 1.0), ("beta_nll", 10.0)):
        err.grad = None
        value_sigma_loss(err, ls, TrainConfig(value_loss=loss)).backward()
        g = err.grad[:, 0].numpy()
        assert g[0] / g[1] == pytest.approx(ratio, rel=1e-6), loss
    cfg = TrainConfig.from_preset("default", epochs=20, seed=0, jitter=0.0, value_loss="beta_nll", **SMALL)
    h = train(bars, range(24), range(24, 32), cfg, None, progress=False).history
    assert np.mean([e["train_loss"] for e in h[-3:]]) < 0.5 * np.mean([e["train_loss"] for e in h[:2]])
    with pytest.raises(TrainError, match="--value-loss"):
        train(bars, range(24), None, TrainConfig.from_preset("default", epochs=1, value_loss="l7", **SMALL), None,
              progress=False)


def test_value_map_undoes_a_compressed_reading_and_the_sensor_serves_it(bars, tmp_path):
    from i2j.sensor.checkpoint import save_checkpoint
    from i2j.errors import CheckpointError
    from i2j.learn.value_map_fit import fit_value_map, isotonic
    from i2j.sensor.value_map import apply_value_map, check_value_map

    assert list(isotonic(np.array([1.0, 3.0, 2.0, 4.0]))) == [1.0, 2.5, 2.5, 4.0]
    rng = np.random.default_rng(0)
    truth = rng.uniform(-5, 5, 600)
    pred = 4.0 * np.tanh(truth / 4.0) + rng.normal(0, 0.03, 600)  # compressed towards the middle near the ends
    m = fit_value_map(pred[:300], truth[:300], 20)
    x, y = check_value_map(m)
    fixed = apply_value_map(pred[300:], x, y)
    before, after = np.abs(pred[300:] - truth[300:]).mean(), np.abs(fixed - truth[300:]).mean()
    assert after < 0.3 * before, (before, after)
    assert apply_value_map(np.array([x[-1] + 1.0]), x, y)[0] == pytest.approx(y[-1] + 1.0)  # slope 1 beyond
    with pytest.raises(TrainError, match="held-out samples"):
        fit_value_map(pred[:5], truth[:5])
    # through training: the map is fitted on the validation set, stored, and applied by JointSensor
    cfg = TrainConfig.from_preset("default", epochs=3, seed=0, jitter=0.0, value_map=4, **SMALL)
    with pytest.raises(TrainError, match="--val-range"):
        train(bars, range(24), None, cfg, None, progress=False)
    bars_val = Dataset(make_bar_dataset(tmp_path / "bv", n=64))
    res = train(bars_val, range(40), range(40, 64), cfg, tmp_path / "m.pt", progress=False)
    _, d = load_checkpoint(tmp_path / "m.pt")
    vm = d["calibration"]["b"]["value_map"]
    assert 2 <= len(vm["x"]) <= 4
    imgs = [bars_val.image(i) for i in range(40, 64)]
    v_map, _ = res.sensor.predict(imgs)
    d2 = dict(d, calibration={j: {k: v for k, v in c.items() if k != "value_map"} for j, c in d["calibration"].items()})
    v_raw, _ = JointSensor.from_checkpoint(d2).predict(imgs)
    assert np.allclose(v_map[:, 1], apply_value_map(v_raw[:, 1], np.asarray(vm["x"]), np.asarray(vm["y"])), atol=1e-5)
    from i2j.learn.adapt import AdaptConfig, adapt_checkpoint

    with pytest.warns(UserWarning, match="value map of the model was dropped"):  # the line is refitted on the raw output
        adapt_checkpoint(str(tmp_path / "m.pt"), bars_val, range(40, 50), tmp_path / "ad.pt",
                         AdaptConfig(correction="line", full_steps=2))
    assert all("value_map" not in c for c in load_checkpoint(tmp_path / "ad.pt")[1]["calibration"].values())
    # the sides correction is fitted on the mapped reading and composed with the map
    info = adapt_checkpoint(str(tmp_path / "m.pt"), bars_val, range(40, 56), tmp_path / "ads.pt", AdaptConfig())
    jb = info["joints"]["b"]
    assert jb["correction"] == "sides"
    x0, x1 = jb["split"]
    v_ad, _ = JointSensor.load(tmp_path / "ads.pt").predict(imgs)
    want = apply_value_map(v_map[:, 1], np.array([x0, x1]), np.array([x0 + jb["offset_below"], x1 + jb["offset_above"]]))
    assert np.allclose(v_ad[:, 1], want, atol=1e-5)
    d["calibration"]["b"]["value_map"] = {"x": [1.0, 0.0], "y": [0.0, 1.0]}
    save_checkpoint(tmp_path / "bad.pt", d)
    with pytest.raises(CheckpointError, match="value_map"):
        JointSensor.load(tmp_path / "bad.pt")


# The shipped recipes as presets: each resolves to exactly the configuration these flags resolve to
# (only the preset's name differs). ccr-real's window, de-drifted labels and σ on forward errors
# are data keys around the training (i2j.learn.recipe), not TrainConfig fields: no flag sets them.
SHIPPED_FLAGS = {
    "ccr-real": "--arch fast_ensemble --members 5 --ensemble-sigma both --input 64x48 --crop 0.25,0,1,0.8 "
                "--equalize gamma --halflife 0 --augment occlusion --augment-p 0.5 --exposure 6 --jitter 0 --epochs 30 "
                "--threads 1 --seed 0",
    "ccr-plain": "--input 64x48 --crop 0.25,0,1,0.8 --halflife 0 --augment none --jitter 0 --epochs 30 "
                 "--threads 1 --seed 0",
    "sim": "--arch fast_ensemble --members 3 --labels true --input 144x96 --halflife 0 --augment all --jitter 0 "
           "--value-map 40 --sigma-bins 8 --slack sim --epochs 40 --threads 2 --seed 0",
}


@pytest.mark.parametrize("preset", sorted(SHIPPED_FLAGS))
def test_shipped_presets_resolve_to_the_shipped_flags(preset):
    from i2j.cli import build_parser
    from i2j.cli.train import train_config

    ap = build_parser()
    base = ["train", "--data", "D", "--out", "M.pt"]
    by_flags = train_config(ap.parse_args(base + SHIPPED_FLAGS[preset].split()), ["a", "b"]).to_dict()
    by_preset = train_config(ap.parse_args(base + ["--preset", preset]), ["a", "b"]).to_dict()
    assert by_flags.pop("preset") == "default" and by_preset.pop("preset") == preset
    assert by_preset == by_flags
    # an option still overrides the preset
    over = train_config(ap.parse_args(base + ["--preset", preset, "--epochs", "3", "--input", "32x24"]), ["a", "b"])
    assert over.epochs == 3 and (over.input["width"], over.input["height"]) == (32, 24)
    assert over.input["crop"] == by_preset["input"]["crop"]


def test_the_robust_preset_is_ccr_real_with_one_network():
    from i2j.cli import build_parser
    from i2j.cli.train import train_config

    ap = build_parser()
    base = ["train", "--data", "D", "--out", "M.pt"]
    flags = SHIPPED_FLAGS["ccr-real"].replace("--arch fast_ensemble --members 5 --ensemble-sigma both ", "")
    by_flags = train_config(ap.parse_args(base + flags.split()), ["a", "b"]).to_dict()
    by_preset = train_config(ap.parse_args(base + ["--preset", "ccr-robust"]), ["a", "b"]).to_dict()
    assert by_flags.pop("preset") == "default" and by_preset.pop("preset") == "ccr-robust"
    assert by_preset == by_flags and by_preset["input"]["equalize"] == "gamma" and by_preset["augment_p"] == 0.5
    assert by_preset["arch"] == "fast"
    with pytest.raises(TrainError, match="--augment-p 1.5: give a probability"):
        train_config(ap.parse_args(base + ["--augment-p", "1.5"]), ["a", "b"])
    with pytest.raises(TrainError, match="--ensemble-sigma is an option of --arch fast_ensemble"):
        train_config(ap.parse_args(base + ["--preset", "ccr-robust", "--ensemble-sigma", "both"]), ["a", "b"])
    # another --arch than the preset's leaves the preset's ensemble options behind
    one = train_config(ap.parse_args(base + ["--preset", "ccr-real", "--arch", "fast", "--dropout", "0.1"]), ["a", "b"])
    assert one.arch == "fast" and one.model_options == {"dropout": 0.1}
    from i2j.sensor.models import build_model
    build_model(one.arch, 2, one.preprocess(), **one.model_options)  # builds (the members option would not)
    with pytest.raises(TrainError, match="--seed -1: give an integer ≥ 0"):
        train_config(ap.parse_args(base + ["--seed", "-1"]), ["a", "b"])


def test_an_occlusion_drawn_on_a_crop_covers_the_share_the_papers_covers_of_the_frame():
    from i2j.learn.train import occlusion_side_on_input
    from i2j.perturb import occlusion_side
    from i2j.sensor.preprocess import Preprocess

    whole = Preprocess(64, 48, "area", None, "bgr")
    assert occlusion_side(64, 48, occlusion_side_on_input(whole)) == occlusion_side(64, 48)  # no crop: the paper's
    crop = Preprocess(64, 48, "area", (0.25, 0.0, 1.0, 0.8), "bgr")
    # the paper's square on a 480×330 frame is 90 px; over the crop's 360×264 px it covers 8.5 %
    share_frame = occlusion_side(480, 330) ** 2 / (360 * 264)
    side = occlusion_side(64, 48, occlusion_side_on_input(crop))
    assert side == 16 and abs(side ** 2 / (64 * 48) - share_frame) < 0.01  # 13 px (5.5 %) without the crop counted


def test_exposure_copies_are_the_whole_frame_under_a_drawn_power_then_resized(bars):
    from i2j.learn.data import exposed_inputs, exposure_powers, load_inputs
    from i2j.perturb import gamma_table
    from i2j.sensor.preprocess import Preprocess

    p = exposure_powers(range(10), 6.0, 0)
    assert p.shape == (10, 2) and (1 <= p[:, 0]).all() and (p[:, 0] <= 6).all()  # copy 0 darkens
    assert (1 / 6 <= p[:, 1]).all() and (p[:, 1] <= 1).all()  # copy 1 brightens
    assert np.array_equal(exposure_powers([3], 6.0, 0), p[3:4])  # a sample's draw is its own
    assert not np.array_equal(exposure_powers(range(10), 6.0, 1), p)
    pre = Preprocess(16, 12, "area", None, "bgr")
    X = load_inputs(bars, range(4), pre)
    X2, E = exposed_inputs(bars, range(4), pre, 6.0, 0)
    assert np.array_equal(X2, X)  # the plain inputs come from the same read
    assert E.shape == (2,) + X.shape and E.dtype == np.uint8
    assert np.array_equal(E[0], pre.batch_uint8([gamma_table(1 / p[n, 0])[bars.image(n)] for n in range(4)]))
    assert E[0].astype(float).mean() < X.mean() < E[1].astype(float).mean()
    # the power before the area average is not the power after it (what the input map would undo)
    assert not np.array_equal(E[0, 0], gamma_table(1 / p[0, 0])[X[0]])


def test_exposure_training_draws_the_copies_and_refuses_bad_values(bars):
    base = TrainConfig.from_preset("default", epochs=2, seed=0, jitter=0.0, **SMALL)
    weights = lambda cfg: train(bars, range(24), None, cfg, None, progress=False).sensor.torch_model().state_dict()
    plain, never, exposed = (weights(c) for c in (base, replace(base, exposure=6.0, exposure_p=0.0),
                                                   replace(base, exposure=6.0)))
    assert all(torch.equal(plain[k], never[k]) for k in plain)  # p 0: the same training, draw for draw
    assert not all(torch.equal(plain[k], exposed[k]) for k in plain)
    with pytest.raises(TrainError, match="--exposure 0.5: give the largest exposure change as a power > 1"):
        train(bars, range(24), None, replace(base, exposure=0.5), None, progress=False)
    with pytest.raises(TrainError, match="--exposure-p 1.5: give a probability"):
        train(bars, range(24), None, replace(base, exposure=6.0, exposure_p=1.5), None, progress=False)
    for bad in (float("inf"), float("nan")):
        with pytest.raises(TrainError, match="--exposure (inf|nan): give the largest exposure change"):
            train(bars, range(24), None, replace(base, exposure=bad), None, progress=False)
    from i2j.cli import build_parser
    from i2j.cli.train import train_config

    ap, base_args = build_parser(), ["train", "--data", "D", "--out", "M.pt"]
    cfg = train_config(ap.parse_args(base_args + ["--exposure", "6", "--exposure-p", "0.3"]), ["a", "b"])
    assert (cfg.exposure, cfg.exposure_p) == (6.0, 0.3)
    assert train_config(ap.parse_args(base_args + ["--preset", "ccr-real", "--exposure-p", "0.3"]), ["a", "b"]).exposure == 6
    with pytest.raises(TrainError, match="--exposure-p is the share of steps .* give --exposure E too"):
        train_config(ap.parse_args(base_args + ["--exposure-p", "0.3"]), ["a", "b"])
    with pytest.raises(TrainError, match="--exposure trains a network on exposure changes; the nearest-neighbour"):
        train_config(ap.parse_args(base_args + ["--arch", "knn", "--exposure", "6"]), ["a", "b"])


def test_a_step_swaps_samples_for_their_exposure_copies_with_the_set_probability(bars):
    from i2j.learn.data import exposed_inputs
    from i2j.learn.train import _Batches
    from i2j.sensor.models import build_model

    cfg = TrainConfig.from_preset("default", epochs=1, seed=0, jitter=0.0, exposure=6.0, **SMALL)
    pre = cfg.preprocess()
    X, E = exposed_inputs(bars, range(24), pre, 6.0, 0)
    model = build_model(cfg.arch, 2, pre, **cfg.model_options)
    idx = np.arange(24)[::-1].copy()
    g = torch.Generator().manual_seed(0)
    for p, lo, hi in ((1.0, 24, 24), (0.0, 0, 0), (0.5, 6, 18)):
        b = _Batches(model, model, pre, X, np.zeros((24, 2)), replace(cfg, exposure_p=p), E)
        x = b.inputs(idx, g, np.random.default_rng(1))
        rows = [next((k for k in range(2) if torch.equal(x[r], pre.tensor(E[k, idx[r]][None])[0])), None)
                for r in range(24)]
        swapped = sum(k is not None for k in rows)
        assert lo <= swapped <= hi, (p, swapped)  # each row is its own sample's copy or its clean input
        assert all(k is not None or torch.equal(x[r], pre.tensor(X[idx[r]][None])[0]) for r, k in enumerate(rows))
    assert {k for k in rows if k is not None} == {0, 1}  # both copies drawn


def test_the_forward_split_trains_on_the_same_exposure_copies(bars, monkeypatch):
    import i2j.learn.train as T

    seen = []
    real = T._fit_model
    monkeypatch.setattr(T, "_fit_model", lambda *a, **k: (seen.append(k.get("exposed")), real(*a, **k))[1])
    cfg = TrainConfig.from_preset("default", epochs=1, seed=0, jitter=0.0, exposure=6.0, forward_block=8, **SMALL)
    train(bars, range(24), None, cfg, None, progress=False)
    assert [e.shape[1] for e in seen] == [24, 16, 8]  # the final model, the forward split, the block before
    assert all(np.array_equal(e, seen[0][:, :e.shape[1]]) for e in seen)
