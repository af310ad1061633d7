"""Acquisition on the simulated rig: the CLI end to end, resume after a kill, rig assembly, and the
1-nearest-neighbour check of issue 3 (the images carry the joints, outside tendon slack)."""

import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from conftest import ROOT
from rig import Dataset, load_rig
from rig.acquisition import acquire, random_targets
from rig.assembly import open_rig
from rig.errors import DatasetError, RigFileError
from rig.rigfile import parse_rig
from rig.sim import A_SETPOINTS, default_rig, in_slack


def i2j(*argv, **kw):
    return subprocess.run([sys.executable, "-m", "i2j", *argv], cwd=ROOT, capture_output=True, text=True, **kw)


def test_dataset_simulate_end_to_end(tmp_path):
    out = tmp_path / "sim"
    r = i2j("dataset", "simulate", "--out", str(out), "--n", "6", "--seed", "3", "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["count"] == 6 and summary["new"] == 6 and summary["image_size"] == [480, 330]
    ds = Dataset(out, check_images="decode")
    assert ds.joints == ["a", "b"] and len(ds) == 6 and ds.image_size() == (480, 330)
    q, qt = ds.labels(), ds.labels(true=True)
    assert np.all(np.isfinite(qt))
    # Labels are the commanded targets; the truth differs by the hidden imperfections, a little.
    target = random_targets(default_rig(), 3)
    assert np.allclose(q, [[target(i)["a"], target(i)["b"]] for i in range(6)])
    assert 0 < np.abs(qt - q).max() < 0.2
    assert np.all(np.diff(ds.times()) > 0) and ds.meta["seed"] == 3 and ds.meta["rig"] == "sim"
    # Asking again for the same count adds nothing; other settings are refused, naming the clash.
    assert json.loads(i2j("dataset", "simulate", "--out", str(out), "--n", "6", "--seed", "3", "--json").stdout)["new"] == 0
    r = i2j("dataset", "simulate", "--out", str(out), "--n", "8", "--seed", "4")
    assert r.returncode == 2 and "seed = 3" in r.stderr
    r = i2j("dataset", "simulate", "--out", str(tmp_path / "x"), "--n", "2", "--size", "480by330")
    assert r.returncode == 2 and "WIDTHxHEIGHT" in r.stderr
    r = i2j("dataset", "simulate", "--out", str(tmp_path / "big"), "--n", "1", "--size", "1080x720", "--randomize", "--json")
    assert r.returncode == 0, r.stderr
    assert Dataset(tmp_path / "big", check_images="decode").image(0).shape == (720, 1080, 3)


def test_resume_after_kill(tmp_path):
    out = tmp_path / "killed"
    p = subprocess.Popen([sys.executable, "-m", "i2j", "dataset", "simulate", "--out", str(out), "--n", "400",
                          "--size", "240x165", "--json"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    labels = out / "labels.csv"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 30:
        if labels.exists() and labels.read_text().count("\n") > 12:
            break
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    kept = len(Dataset(out))
    assert 10 < kept < 400
    r = i2j("dataset", "simulate", "--out", str(out), "--n", str(kept + 15), "--size", "240x165", "--json")
    assert r.returncode == 0, r.stderr
    ds = Dataset(out, check_images="decode")
    assert len(ds) == kept + 15 and [s.index for s in ds] == list(range(kept + 15))
    target = random_targets(default_rig(), 0)
    assert np.allclose(ds.labels(), [[target(i)["a"], target(i)["b"]] for i in range(len(ds))])
    assert np.all(np.diff(ds.times()) > 0)
    assert not [f for f in os.listdir(out / "images") if f.endswith(".tmp")]


def test_bad_rig_file_keys_and_values_are_refused():
    ok = {"camera": {"source": "sim"}, "joint": [{"name": "b", "servo": "sim"}]}
    parse_rig(ok)
    for extra, msg in (({"stiction": 0.1}, r"unknown key\(s\) \['stiction'\]"), ({"drop": 1.5}, r"drop = 1.5 must be in \[0, 1\)"),
                       ({"max_speed": 0}, "max_speed = 0.0 must be > 0"), ({"deadband": -0.01}, "deadband = -0.01 must be ≥ 0"),
                       ({"gain": 0}, "gain must not be 0"), ({"tau": "fast"}, "tau = 'fast' must be float")):
        bad = {"camera": {"source": "sim"}, "joint": [{"name": "b", "servo": "sim", **extra}]}
        with pytest.raises(RigFileError, match=msg):
            parse_rig(bad)
    strange = parse_rig({"camera": {"source": "sim"}, "joint": [{"name": "elbow", "servo": "sim"}]})
    with pytest.raises(RigFileError, match="draws joints"):
        open_rig(strange)
    mixed = parse_rig({"camera": {"source": "sim"}, "joint": [{"name": "b", "servo": "dynamixel", "port": "/dev/null0"}]})
    with pytest.raises(RigFileError, match="films the simulated arm"):
        open_rig(mixed)


def test_rig_file_imperfections_reach_the_simulated_servo():
    cfg = parse_rig({"camera": {"source": "sim", "width": 64, "height": 44},
                     "joint": [{"name": "b", "servo": "sim", "offset": 0.2, "gain": 1.0, "drop": 0.0, "min": -3, "max": 3}]})
    with open_rig(cfg) as rig:
        rig.servos["b"].command(1.0)
        rig.clock.sleep(2.0)
        assert rig.truth()["b"] == pytest.approx(0.2 + 0.005113 * round(1.0 / 0.005113), abs=1e-9)
        assert rig.camera.read().image.shape == (44, 64, 3)
    assert load_rig("sim").joint_names == ["a", "b"]


def _features(ds):
    return np.stack([cv2.resize(cv2.cvtColor(ds.image(i), cv2.COLOR_BGR2GRAY), (48, 33),
                                interpolation=cv2.INTER_AREA).ravel() for i in range(len(ds))]).astype(np.float32)


def test_nearest_neighbour_in_pixel_space_reads_the_joints_outside_slack(tmp_path):
    """Issue 3: a 1-NN regressor on downscaled pixels, trained on one seed's set, predicts another
    seed's set with MAE ≤ 0.1 rad outside slack. Small here (a at the five set-points, 240×165);
    ``scripts/sim_nearest_neighbour.py`` runs it at full size with a uniform in its limits."""
    cfg = default_rig()
    cfg.camera.width, cfg.camera.height = 240, 165
    sets = {}
    for name, seed, n in (("train", 0, 800), ("test", 1, 100)):
        with open_rig(cfg, seed=seed) as rig:
            acquire(rig, tmp_path / name, n, seed=seed, targets=random_targets(cfg, seed, {"a": A_SETPOINTS}),
                    progress=False, fsync=False)
        sets[name] = Dataset(tmp_path / name)
    xtr, xte = _features(sets["train"]), _features(sets["test"])
    d = (xte ** 2).sum(1)[:, None] - 2 * xte @ xtr.T + (xtr ** 2).sum(1)[None]
    pred = sets["train"].labels()[d.argmin(1)]
    truth = sets["test"].labels()
    outside = np.array([not in_slack({"b": b}, margin=0.15) for b in sets["test"].labels(true=True)[:, 1]])
    assert outside.sum() >= 40
    mae = np.abs(pred - truth)[outside].mean(0)
    assert mae[0] <= 0.1 and mae[1] <= 0.1, mae
    # Inside slack the picture cannot tell b apart: the same regressor is far off there.
    assert np.abs(pred - truth)[~outside, 1].mean() > 0.2


def test_acquisition_switches_the_gripper_on_first(tmp_path):
    """The protocol on a rig with a gripper: the real rig.gripper code over a pseudo-terminal."""
    from rig.sim.gripper_emulator import GripperEmulator

    with GripperEmulator() as emu:
        cfg = parse_rig({"camera": {"source": "sim", "width": 64, "height": 44},
                         "joint": [{"name": "a", "servo": "sim", "min": 9.4, "max": 11.2},
                                   {"name": "b", "servo": "sim", "min": -5.24, "max": 5.24}],
                         "gripper": {"port": emu.port}})
        with open_rig(cfg) as rig:
            summary = acquire(rig, tmp_path / "g", 3, progress=False, fsync=False)
        assert summary["count"] == 3 and emu.on and "G1" in emu.commands
