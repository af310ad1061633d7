"""Session adaptation: a drifted rig (gain and offset changed) corrected from a few frames."""

import json

import numpy as np
import pytest

from i2j.adapt import AdaptConfig, adapt_checkpoint, fit_affine, loo_affine_residuals
from i2j.checkpoint import load_checkpoint
from i2j.cli import main
from i2j.errors import TrainError
from i2j.sensor import JointSensor
from i2j.train import TrainConfig, train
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
    info_a = adapt_checkpoint(str(res.checkpoint_path), new, range(8), tmp_path / "aff.pt", AdaptConfig(full_steps=0))
    assert 1.05 < info_a["joints"]["b"]["gain"] < 1.5
    after_a, _ = JointSensor.load(tmp_path / "aff.pt").predict([new.image(i) for i in test])
    assert (np.abs(after_a - y).mean(0) < mae_before).all()
    _, d = load_checkpoint(out)
    rec = d["provenance"]["adapted_on"][-1]
    assert rec["range"] == "0:8" and rec["n"] == 8 and rec["dataset_name"] == "new"
    assert d["calibration"]["b"]["on"].startswith("adaptation")
    # the head fine-tune variant runs too and does not make things worse than no adaptation
    info2 = adapt_checkpoint(str(res.checkpoint_path), new, range(8), tmp_path / "a2.pt", AdaptConfig(full_steps=0, head_steps=30))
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

    from i2j.checkpoint import save_checkpoint

    root, res = trained
    new = Dataset(make_bar_dataset(tmp_path / "new", n=12, seed=5, gain=1.25, offset=0.2))
    d = torch.load(res.checkpoint_path, weights_only=True)
    for j in ("a", "b"):  # bands that narrow σ everywhere: the sensor applies them after adaptation too
        d["calibration"][j]["sigma_bins"] = {"edges": [0.0], "factor": [0.25, 0.25]}
    save_checkpoint(tmp_path / "banded.pt", d)
    adapt_checkpoint(str(tmp_path / "banded.pt"), new, range(12), tmp_path / "ad.pt", AdaptConfig(full_steps=0))
    imgs = [new.image(i) for i in range(12)]
    old, _ = JointSensor.load(res.checkpoint_path, fast=False).predict(imgs)
    _, sig = JointSensor.load(tmp_path / "ad.pt", fast=False).predict(imgs)
    y = new.labels()[:12]
    for k in range(2):  # the served 2σ holds the share of leave-one-out errors adaptation aims at
        r = np.abs(loo_affine_residuals(old[:, k], y[:, k], AdaptConfig().prior))
        assert np.quantile(r / sig[:, k], AdaptConfig().cover) <= 2.0 * (1 + 1e-4)
