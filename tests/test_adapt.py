"""Session adaptation: a drifted rig (gain and offset changed) corrected from a few frames."""

import json

import numpy as np
import pytest

from i2j.learn.adapt import AdaptConfig, adapt_checkpoint, compose_value_maps
from i2j.learn.drift import apply_sides, fit_affine, fit_offset, fit_sides, loo_affine_residuals, loo_sides_residuals
from i2j.sensor.value_map import apply_value_map
from i2j.sensor.checkpoint import load_checkpoint
from i2j.cli import main
from i2j.errors import TrainError
from i2j.sensor import JointSensor
from i2j.learn.train import TrainConfig, train
from net_helpers import make_bar_dataset
from rig.dataset import Dataset
from test_train import SMALL


def test_fit_affine_recovers_gain_and_offset():
    rng = np.random.default_rng(0)
    pred = rng.uniform(-5, 5, 20)
    truth = 0.3 + 1.2 * pred + rng.normal(0, 0.01, 20)
    a, k = fit_affine(pred, truth, prior=0.0)
    assert abs(k - 1.2) < 0.005 and abs(a - 0.3) < 0.02
    a2, k2 = fit_affine(pred, truth, prior=2.0)  # the prior (2 frames' worth) shrinks towards the identity
    assert 1.15 < k2 < k and abs(a2) < abs(a)
    # with no information the prior keeps the identity
    a0, k0 = fit_affine(np.array([1.0, 1.0]), np.array([1.0, 1.0]), prior=2.0)
    assert abs(k0 - 1) < 0.05 and abs(a0) < 0.05
    r = loo_affine_residuals(pred, truth, 0.0)
    assert r.shape == (20,) and np.abs(r).mean() < 0.05


def test_fit_sides_finds_each_sides_offset_and_the_split():
    rng = np.random.default_rng(1)
    pred = rng.uniform(-5, 5, 20)
    truth = pred + np.where(pred < 1.0, -0.6, 0.1) + rng.normal(0, 0.01, 20)
    fit = fit_sides(pred, truth, prior=0.0, min_side=3)
    x0, x1 = fit["x"]
    assert x0 < 1.0 < x1 and not ((pred > x0) & (pred < x1)).any()  # the gap that holds the split
    assert abs(fit["below"] + 0.6) < 0.02 and abs(fit["above"] - 0.1) < 0.02
    assert np.abs(apply_sides(pred, fit) - truth).max() < 0.05
    # beyond the frames each side keeps its offset (nothing of the range is forgotten)
    assert np.allclose(apply_sides(np.array([-50.0, 50.0]), fit), [-50.6, 50.1], atol=0.02)
    shrunk = fit_sides(pred, truth, prior=5.0, min_side=3)  # the prior pulls each offset towards 0
    assert abs(shrunk["below"]) < abs(fit["below"]) and abs(shrunk["above"]) < abs(fit["above"])
    r = loo_sides_residuals(pred, truth, 0.0, 3)
    assert r.shape == (20,) and np.median(np.abs(r)) < 0.05
    assert fit_sides(pred[:5], truth[:5], min_side=3) is None  # 3 a side needs 6 frames
    assert fit_sides(np.ones(8), np.ones(8)) is None  # no gap to split at
    one = fit_offset(np.full(8, 2.0), np.full(8, 2.3), prior=0.0)  # then one offset for the whole joint
    assert np.allclose(apply_sides(np.array([-9.0, 2.0, 9.0]), one), [-8.7, 2.3, 9.3])


def test_compose_value_maps_is_the_maps_one_after_the_other():
    inner = {"x": [-1.0, 0.0, 0.5, 2.0], "y": [-1.2, -0.1, -0.1, 2.3]}  # a flat stretch too
    outer = {"x": [-0.5, 0.2], "y": [-0.9, 0.5]}
    both = compose_value_maps(inner, outer)
    v = np.linspace(-4, 5, 301)
    want = apply_value_map(apply_value_map(v, np.array(inner["x"]), np.array(inner["y"])),
                           np.array(outer["x"]), np.array(outer["y"]))
    got = apply_value_map(v, np.array(both["x"]), np.array(both["y"]))
    assert np.abs(got - want).max() < 1e-9
    assert compose_value_maps(None, outer) == outer


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("adapt")
    ds = Dataset(make_bar_dataset(root / "old", n=48, seed=0))
    cfg = TrainConfig.from_preset("default", epochs=30, seed=0, jitter=0.0, **SMALL)
    res = train(ds, range(40), range(40, 48), cfg, root / "old.pt", progress=False)
    return root, res


def test_adaptation_lowers_the_error_on_a_shifted_set(trained, tmp_path):
    root, res = trained
    # today's rig: the same images mean 1.25× the angle, plus an offset (tendons stretched)
    new = Dataset(make_bar_dataset(tmp_path / "new", n=40, seed=5, gain=1.25, offset=0.2))
    test = list(range(8, 40))
    y = new.labels()[test]
    before, _ = res.sensor.predict([new.image(i) for i in test])
    out = tmp_path / "adapted.pt"
    info = adapt_checkpoint(str(res.checkpoint_path), new, range(8), out, AdaptConfig())
    after, sig = JointSensor.load(out).predict([new.image(i) for i in test])
    mae_before = np.abs(before - y).mean(0)
    mae_after = np.abs(after - y).mean(0)
    assert (mae_after < 0.7 * mae_before).all(), (mae_before, mae_after)
    # the gain/offset fit alone (no fine-tune) finds the rig's new gain
    info_a = adapt_checkpoint(str(res.checkpoint_path), new, range(8), tmp_path / "aff.pt", AdaptConfig(correction="line"))
    assert 1.05 < info_a["joints"]["b"]["gain"] < 1.5
    after_a, _ = JointSensor.load(tmp_path / "aff.pt").predict([new.image(i) for i in test])
    assert (np.abs(after_a - y).mean(0) < mae_before).all()
    _, d = load_checkpoint(out)
    rec = d["provenance"]["adapted_on"][-1]
    assert rec["range"] == "0:8" and rec["n"] == 8 and rec["dataset_name"] == "new"
    assert d["calibration"]["b"]["on"].startswith("adaptation")
    # the head fine-tune variant runs too and does not make things worse than no adaptation
    info2 = adapt_checkpoint(str(res.checkpoint_path), new, range(8), tmp_path / "a2.pt", AdaptConfig(correction="line", head_steps=30))
    after2, _ = JointSensor.load(tmp_path / "a2.pt").predict([new.image(i) for i in test])
    assert (np.abs(after2 - y).mean(0) < mae_before).all()


def test_adapt_cli_and_bad_input(trained, tmp_path, capsys):
    root, res = trained
    new = make_bar_dataset(tmp_path / "new", n=12, seed=7, gain=1.1)
    out = tmp_path / "cli.pt"
    rc = main(["adapt", "--model", str(res.checkpoint_path), "--data", str(new), "--out", str(out),
               "--range", "0:6", "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["n"] == 6 and set(s["joints"]) == {"a", "b"} and s["seconds"] < 30
    rc = main(["adapt", "--model", str(res.checkpoint_path), "--data", str(new), "--out", str(out), "--range", "0:1"])
    assert rc == 2 and "at least 2" in capsys.readouterr().err


def test_adaptation_fits_sigma_on_top_of_the_checkpoints_bands(trained, tmp_path):
    import torch

    from i2j.sensor.checkpoint import save_checkpoint

    root, res = trained
    new = Dataset(make_bar_dataset(tmp_path / "new", n=12, seed=5, gain=1.25, offset=0.2))
    d = torch.load(res.checkpoint_path, weights_only=True)
    for j in ("a", "b"):  # bands that narrow σ everywhere: the sensor applies them after adaptation too
        d["calibration"][j]["sigma_bins"] = {"edges": [0.0], "factor": [0.25, 0.25]}
    save_checkpoint(tmp_path / "banded.pt", d)
    adapt_checkpoint(str(tmp_path / "banded.pt"), new, range(12), tmp_path / "ad.pt", AdaptConfig(correction="line"))
    imgs = [new.image(i) for i in range(12)]
    old, _ = JointSensor.load(res.checkpoint_path).predict(imgs)
    _, sig = JointSensor.load(tmp_path / "ad.pt").predict(imgs)
    y = new.labels()[:12]
    for k in range(2):  # the served 2σ holds the share of leave-one-out errors adaptation aims at
        r = np.abs(loo_affine_residuals(old[:, k], y[:, k], AdaptConfig().prior))
        assert np.quantile(r / sig[:, k], AdaptConfig().cover) <= 2.0 * (1 + 1e-4)


def test_sides_adaptation_corrects_each_tendons_drift_and_writes_a_value_map(trained, tmp_path):
    root, res = trained
    # today's rig: below q = 0 the joint reads 0.4 rad too high, above it 0.25 rad too low
    new = Dataset(make_bar_dataset(tmp_path / "new", n=40, seed=5, sides=(0.0, -0.4, 0.25)))
    test = list(range(12, 40))
    imgs = [new.image(i) for i in test]
    y = new.labels()[test]
    before, _ = res.sensor.predict(imgs)
    info_s = adapt_checkpoint(str(res.checkpoint_path), new, range(12), tmp_path / "s.pt", AdaptConfig())
    info_l = adapt_checkpoint(str(res.checkpoint_path), new, range(12), tmp_path / "l.pt", AdaptConfig(correction="line"))
    after_s, sig_s = JointSensor.load(tmp_path / "s.pt").predict(imgs)
    after_l, _ = JointSensor.load(tmp_path / "l.pt").predict(imgs)
    mae_b, mae_s, mae_l = (np.abs(p - y).mean(0) for p in (before, after_s, after_l))
    assert (mae_s < 0.6 * mae_b).all() and (mae_s < mae_l).all(), (mae_b, mae_s, mae_l)
    jb = info_s["joints"]["b"]
    assert jb["correction"] == "sides" and jb["offset_below"] < -0.2 and jb["offset_above"] > 0.1
    _, d = load_checkpoint(tmp_path / "s.pt")
    assert len(d["calibration"]["b"]["value_map"]["x"]) >= 2
    assert d["provenance"]["adapted_on"][-1]["config"]["correction"] == "sides"
    # σ from the leave-one-out residuals of the same correction: 2σ holds most of the new errors
    assert (np.abs(after_s - y) < 2 * sig_s).mean() > 0.8
    with pytest.raises(TrainError, match="unknown adaptation correction"):
        adapt_checkpoint(str(res.checkpoint_path), new, range(12), tmp_path / "x.pt", AdaptConfig(correction="spline"))


def test_adaptation_drops_a_coupled_map_and_says_so(trained, tmp_path):
    root, res = trained
    from i2j.sensor.checkpoint import read_checkpoint, save_checkpoint

    d = read_checkpoint(res.checkpoint_path)
    cmap = {"other": "a", "other_knots": [-1.0, 1.0], "knots": [-2.0, 2.0], "correction": [[0.0, 0.05], [0.0, -0.05]]}
    d["calibration"]["b"]["coupled_map"] = cmap
    src = save_checkpoint(tmp_path / "coupled.pt", d)
    new = Dataset(make_bar_dataset(tmp_path / "new", n=10, seed=5, gain=1.1))
    with pytest.warns(UserWarning, match="coupled map was dropped"):
        adapt_checkpoint(str(src), new, range(8), tmp_path / "out.pt", AdaptConfig())
    out = read_checkpoint(tmp_path / "out.pt")
    assert "coupled_map" not in out["calibration"]["b"]
    assert any("coupled map" in w for w in out["provenance"]["warnings"])
