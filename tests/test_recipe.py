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
    cfg = TrainConfig.from_preset("ccr-robust", joints=list(ds.joints), epochs=2, input={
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


def test_pretrain_trains_on_every_sample_given_then_the_window_from_it(sim_data, tmp_path, monkeypatch):
    import torch

    from dataclasses import replace

    import i2j.learn.recipe as recipe
    from i2j.errors import TrainError
    from i2j.learn.recipe import WindowFit, train_preset
    from i2j.learn.train import TrainConfig
    from i2j.sensor.checkpoint import read_checkpoint
    from rig.dataset import Dataset

    torch.set_num_threads(1)
    ds = Dataset(sim_data)
    cfg = TrainConfig.from_preset("ccr-robust", joints=list(ds.joints), epochs=1, exposure=0.0, input={
        "width": 32, "height": 32, "interpolation": "area", "crop": None, "color": "bgr", "mean": None, "std": None})
    seen, real = [], recipe.train

    def spy(data, idx, val, config, **kw):  # every training the recipe runs: its samples, epochs, start
        seen.append((list(idx), config.epochs, config.init is not None, config.transfer_fraction))
        return real(data, idx, val, config, **kw)

    monkeypatch.setattr(recipe, "train", spy)
    how = WindowFit(window=30, dedrift=5, sigma_calib=15, sigma_history=2, pretrain=2)
    res = train_preset(ds, list(range(10, 100)), None, cfg, how, tmp_path / "m.pt", progress=False)
    # the final fit, then σ's pseudo-origins at 85 and 70: each pre-trains (2 epochs) on samples
    # before its own end only, then trains its window from those weights, all at the fine-tuning rate
    assert len(seen) == 6
    for (pre, win), end in zip(zip(seen[::2], seen[1::2]), (100, 85, 70)):
        assert pre[1] == 2 and not pre[2] and max(pre[0]) == end - 1 and min(pre[0]) >= 10
        assert win[0] == list(range(end - 30, end)) and win[1] == 1 and win[2] and win[3] == 0.0
    d = read_checkpoint(tmp_path / "m.pt")
    assert d["provenance"]["train_range"] == "70:100" and d["provenance"]["recipe"]["pretrain"] == 2
    assert d["provenance"]["init"]["train_range"] == "10:100" and "pre-trained by the recipe" in d["provenance"]["init"]["checkpoint"]
    assert d["config"]["init"] is None  # the pre-training's file was temporary: no path is kept
    assert d["config"]["transfer_fraction"] == cfg.transfer_fraction  # the config given, as for any preset
    # the same window from scratch at the same rates: other weights (the pre-training was loaded)
    monkeypatch.setattr(recipe, "train", real)
    plain = train_preset(ds, list(range(10, 100)), None, replace(cfg, transfer_fraction=0.0),
                         WindowFit(window=30, dedrift=5), tmp_path / "p.pt", progress=False)
    p = read_checkpoint(plain.checkpoint_path)["state_dict"]
    assert any(not torch.equal(v, p[k]) for k, v in d["state_dict"].items() if v.is_floating_point())
    assert np.isfinite(res.sensor.predict([ds.image(0)])[0]).all()
    # the older samples with a joint outside the window's range are left out: another set-up of a
    # (10–39), and one sample with b beyond the window's largest
    from i2j.learn.recipe import Relabelled, pretrain_samples

    y = ds.labels()
    moved = np.c_[np.full(30, y[:, 0].max() + 1.0), y[10:40, 1]]
    other = Relabelled(Relabelled(ds, range(10, 40), moved), [50], np.array([[y[70:100, 0].mean(), y[70:100, 1].max() + 0.5]]))
    kept = pretrain_samples(other, list(range(10, 100)), how)
    assert not set(kept) & set(range(10, 40)) and 50 not in kept and set(range(70, 100)) <= set(kept)
    for bad, msg in ((WindowFit(pretrain=2), "needs a window"), (WindowFit(window=30, pretrain=-1), "≥ 0")):
        with pytest.raises(TrainError, match=msg):
            train_preset(ds, list(range(10, 100)), None, cfg, bad, None, progress=False)
    with pytest.raises(TrainError, match="--forward-block"):
        train_preset(ds, list(range(10, 100)), None, replace(cfg, forward_block=10), how, None, progress=False)
    from i2j.cli import main as cli

    for preset, n, msg in (("default", "2", "needs a window"), ("ccr-real", "-1", "≥ 0")):  # i2j train --pretrain
        assert cli(["train", "--data", str(sim_data), "--out", str(tmp_path / "t.pt"), "--preset", preset,
                    "--pretrain", n, "--no-progress"]) == 2
        assert not (tmp_path / "t.pt").exists()
    with pytest.raises(TrainError, match="no network to pre-train"):
        train_preset(ds, list(range(10, 100)), None, TrainConfig.from_preset("knn", joints=list(ds.joints)), how, None,
                     progress=False)


def test_a_plain_preset_is_a_plain_training(sim_data, tmp_path):
    from i2j.learn.recipe import WindowFit, train_preset
    from i2j.learn.train import TrainConfig
    from rig.dataset import Dataset

    ds = Dataset(sim_data)
    cfg = TrainConfig.from_preset("default", joints=list(ds.joints), epochs=1, threads=1)
    res = train_preset(ds, list(range(40)), list(range(40, 60)), cfg, WindowFit(), tmp_path / "d.pt", progress=False)
    assert "validation" in res.calibration["b"]["on"] and "forward_factor" not in res.calibration["b"]


def test_a_flag_the_recipe_would_ignore_is_refused(sim_data, tmp_path, capsys):
    from i2j.errors import TrainError
    from i2j.learn.recipe import WindowFit, train_preset
    from i2j.learn.train import TrainConfig
    from rig.dataset import Dataset

    ds = Dataset(sim_data)
    window = (TrainConfig.from_preset("ccr-real", joints=list(ds.joints), epochs=1), WindowFit(window=50, dedrift=5))
    knn = (TrainConfig.from_preset("knn", joints=list(ds.joints)), WindowFit())
    for (cfg, how), who in ((window, "preset 'ccr-real'"), (knn, "the nearest-neighbour reader")):
        with pytest.raises(TrainError, match=f"--val-range: {who}.*leave --val-range out"):
            train_preset(ds, list(range(80)), list(range(80, 100)), cfg, how, None, progress=False)
        with pytest.raises(TrainError, match=f"--resume: {who}.*leave --resume out"):
            train_preset(ds, list(range(80)), None, cfg, how, tmp_path / "m.pt", progress=False, resume=True)
    assert not (tmp_path / "m.pt").exists()  # refused before anything trains
    # on the command line: one line naming the flag, exit 2
    args = ["train", "--data", str(sim_data), "--out", str(tmp_path / "k.pt"), "--no-progress"]
    assert main(args + ["--preset", "knn", "--val-range", "100:120"]) == 2
    err = capsys.readouterr().err
    assert "--val-range: the nearest-neighbour reader" in err and "Traceback" not in err
    assert main(args + ["--preset", "ccr-real", "--resume"]) == 2
    assert "--resume: preset 'ccr-real'" in capsys.readouterr().err


def test_a_backtest_recipe_starts_every_training_from_init(sim_data, tmp_path, capsys):
    import torch

    from i2j.evaluate.backtest import preset_recipe
    from i2j.learn.train import TrainConfig, train
    from i2j.sensor.checkpoint import read_checkpoint
    from rig.dataset import Dataset

    torch.set_num_threads(1)
    ds = Dataset(sim_data)
    pre = tmp_path / "pre.pt"
    train(ds, range(40), None, TrainConfig.from_preset("ccr-robust", joints=list(ds.joints), epochs=1, threads=1), pre,
          progress=False)
    rec = preset_recipe("ccr-robust", tmp_path, init=str(pre), data={"window": 30, "sigma_history": 0},
                        config={"epochs": 1}, label="warm")
    assert rec.name == "warm"
    sensor = rec.fit(ds, list(range(100)))
    d = read_checkpoint(sensor.checkpoint_path)
    assert d["config"]["init"] == str(pre) and d["config"]["epochs"] == 1
    assert d["provenance"]["train_range"] == "70:100" and d["provenance"]["init"]["train_range"] == "0:40"
    with pytest.raises(ValueError, match="no network weights"):
        preset_recipe("knn", tmp_path, init=str(pre))
    with pytest.raises(ValueError, match="unknown data keys"):
        preset_recipe("ccr-real", tmp_path, data={"windw": 3})
    # the command line: a checkpoint that is not there is one line, exit 2
    rc = main(["backtest", "--data", str(sim_data), "--origins", "100", "--horizon", "20", "--preset", "ccr-real",
               "--init", str(tmp_path / "none.pt"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "--init" in err and "Traceback" not in err
    assert main(["backtest", "--data", str(sim_data), "--origins", "100", "--horizon", "20", "--preset", "knn",
                 "--init", str(pre), "--no-progress"]) == 2
    assert "no network weights" in capsys.readouterr().err


@pytest.mark.parametrize("seeds, msg", [("0,x", "not a comma list"), ("1,1", "different integers"),
                                         ("-1,2", "≥ 0"), ("", None)])
def test_backtest_seeds_are_checked_before_anything_trains(sim_data, capsys, seeds, msg):
    args = ["backtest", "--data", str(sim_data), "--origins", "100", "--horizon", "20", "--no-progress"]
    if msg is None:  # a nearest-neighbour preset has no seed
        assert main(args + ["--preset", "knn", "--seeds", "0,1"]) == 2
        assert "nearest-neighbour reader, the same for any seed" in capsys.readouterr().err
        return
    assert main(args + ["--preset", "ccr-robust", f"--seeds={seeds}"]) == 2
    err = capsys.readouterr().err
    assert msg in err and "--seeds" in err and "Traceback" not in err


def test_backtest_threads_and_seeds_reach_a_preset_that_sets_its_own(sim_data, tmp_path, capsys):
    """`i2j backtest --threads N --seeds S,T` trains with N threads and each seed even where the
    preset names its own (ccr-robust: 1 thread, seed 0); the figures are the seeds' mean."""
    import json
    from pathlib import Path

    from i2j.sensor.checkpoint import read_checkpoint

    work = tmp_path / "work"
    assert main(["backtest", "--data", str(sim_data), "--origins", "100", "--horizon", "20", "--preset", "ccr-robust",
                 "--window", "30", "--threads", "2", "--seeds", "3,4", "--workdir", str(work), "--no-progress",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    cks = sorted(Path(work).rglob("*.pt"))
    assert cks and all(read_checkpoint(p)["config"]["threads"] == 2 for p in cks)
    assert {read_checkpoint(p)["config"]["seed"] for p in cks} == {3, 4}
    assert out["seeds"] == [3, 4]
    row = out["joints"]["b"]["per_origin"][0]
    assert len(row["seed_mae"]) == 2 and row["mae"] == pytest.approx(np.mean(row["seed_mae"]))


def test_backtest_members_train_an_ensemble_preset_with_that_many_networks(sim_data, tmp_path, capsys):
    """`i2j backtest --members N` trains an ensemble preset (ccr-real: five) with N networks, names
    the recipe so, and is refused in one line for a preset that is not an ensemble or N < 2."""
    import json
    from pathlib import Path

    from i2j.sensor.checkpoint import read_checkpoint

    args = ["backtest", "--data", str(sim_data), "--origins", "100", "--horizon", "20", "--no-progress"]
    for preset, n, msg in (("ccr-robust", "3", "not an ensemble"), ("knn", "3", "not an ensemble"),
                           ("ccr-real", "1", "at least 2 networks")):
        assert main(args + ["--preset", preset, "--members", n]) == 2
        err = capsys.readouterr().err
        assert msg in err and "--members" in err and "Traceback" not in err
    work = tmp_path / "work"
    assert main(args + ["--preset", "ccr-real", "--members", "2", "--window", "30", "--workdir", str(work),
                        "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    cks = sorted(Path(work).rglob("*.pt"))
    assert cks and all(read_checkpoint(p)["config"]["model_options"] == {"members": 2, "sigma": "both"} for p in cks)
    assert out["recipe"] == "ccr-real x2"


def test_backtest_draws_is_refused_without_perturb_and_reads_each_draw(sim_data, capsys):
    """`i2j backtest --draws N` reads each perturbed test sample N times (its command says so); it is
    refused in one line below 1 or without --perturb."""
    import json

    args = ["backtest", "--data", str(sim_data), "--origins", "100", "--horizon", "20", "--no-progress"]
    for extra in (["--draws", "3"], ["--perturb", "occlusion", "--draws", "0"]):
        assert main(args + extra) == 2
        err = capsys.readouterr().err
        assert "--draws" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main(args + ["--perturb", "occlusion", "--draws", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["draws"] == 3 and "occlusion" in out["joints"]["b"]["perturbed"]
    assert main(args + ["--perturb", "occlusion", "--draws", "2"]) == 0
    assert "--perturb occlusion --draws 2" in capsys.readouterr().out  # the report's command


def test_backtest_start_and_pretrain_are_checked_and_reach_the_protocol(sim_data, capsys, monkeypatch):
    """`i2j backtest --start S` trains on samples from S on (its command says so); --start at or
    after an origin, a negative --pretrain, and --pretrain on a nearest-neighbour reader are one line each."""
    args = ["backtest", "--data", str(sim_data), "--origins", "80,100", "--horizon", "20", "--no-progress"]
    for extra, msg in ((["--start", "80"], "--start 80"), (["--start", "-1"], "--start -1"),
                       (["--preset", "ccr-real", "--pretrain", "-1"], "--pretrain -1"),
                       (["--preset", "knn", "--pretrain", "5"], "no network to pre-train")):
        assert main(args + extra) == 2
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    import i2j.evaluate.backtest as bt

    starts, real = [], bt.backtest

    def spy(ds, recipe, origins, horizon=100, adapt=0, start=0, **kw):
        res = real(ds, recipe, origins, horizon, adapt, start, **kw)
        starts.append([p["train"] for p in res["origins"]])
        return res

    monkeypatch.setattr(bt, "backtest", spy)
    assert main(args + ["--start", "40"]) == 0
    assert "--origins 80,100 --preset knn --start 40" in capsys.readouterr().out  # the report's command
    assert starts == [[[40, 80], [40, 100]]] * 2  # the baseline and the recipe trained from 40 on
