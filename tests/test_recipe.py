"""A preset's data side (i2j.learn.recipe): the window, de-drifted labels, σ on forward errors."""

from __future__ import annotations

import numpy as np
import pytest

from i2j.cli import main


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("recipe") / "sim"
    assert main(["dataset", "simulate", "--out", str(out), "--n", "120", "--seed", "5"]) == 0
    return out


def test_the_window_trains_on_the_newest_and_sigma_is_scaled_on_forward_errors(sim_data, tmp_path):
    import torch

    from i2j.learn.recipe import WindowFit, forward_factor, train_preset
    from i2j.learn.train import TrainConfig
    from i2j.sensor.checkpoint import read_checkpoint
    from rig.dataset import Dataset

    torch.set_num_threads(1)
    ds = Dataset(sim_data)
    cfg = TrainConfig.from_preset("ccr-real", joints=list(ds.joints), epochs=2, input={
        "width": 32, "height": 32, "interpolation": "area", "crop": None, "color": "bgr", "mean": None, "std": None})
    how = WindowFit(window=50, dedrift=5, sigma_calib=20, sigma_history=2, sigma_cover=0.9)
    res = train_preset(ds, list(range(110)), None, cfg, how, tmp_path / "m.pt", progress=False)
    d = read_checkpoint(tmp_path / "m.pt")
    assert d["provenance"]["train_range"] == "60:110"  # the newest 50 of the 110 given
    assert d["provenance"]["recipe"]["sigma_history"] == 2
    # the same training without the forward σ, and the factor computed on its own: their product
    plain = train_preset(ds, list(range(110)), None, cfg, WindowFit(window=50, dedrift=5), tmp_path / "p.pt",
                         progress=False)
    factor, stats, _ = forward_factor(ds, list(range(110)), cfg, how)
    assert stats["n"] == 40
    for j, name in enumerate(ds.joints):
        c = res.calibration[name]
        assert c["forward_factor"] == pytest.approx(factor[j])
        assert c["sigma_scale"] == pytest.approx(plain.calibration[name]["sigma_scale"] * factor[j])
        assert "forward errors at 2 pseudo-origins 20 apart (40 errors" in c["on"]
        assert c["cover_2s"] == pytest.approx(stats["cover_2s"][j]) and c["cover_2s"] >= 0.9  # 2σ holds 90 % of them
        assert c["train_mae"] == pytest.approx(plain.calibration[name]["mae"])
    # de-drifted labels: the window's labels are moved, the others are left alone
    from i2j.learn.recipe import dedrifted

    moved = dedrifted(ds, list(range(60, 110)), 5).labels()
    assert not np.allclose(moved[60:110, 1], ds.labels()[60:110, 1])
    np.testing.assert_array_equal(moved[:60], ds.labels()[:60])


def test_a_plain_preset_is_a_plain_training(sim_data, tmp_path):
    from i2j.learn.recipe import WindowFit, train_preset
    from i2j.learn.train import TrainConfig
    from rig.dataset import Dataset

    ds = Dataset(sim_data)
    cfg = TrainConfig.from_preset("default", joints=list(ds.joints), epochs=1, threads=1)
    res = train_preset(ds, list(range(40)), list(range(40, 60)), cfg, WindowFit(), tmp_path / "d.pt", progress=False)
    assert "validation" in res.calibration["b"]["on"] and "forward_factor" not in res.calibration["b"]
