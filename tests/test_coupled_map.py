"""The coupled map: a joint's reading corrected by two joints' readings, fitted on held-out frames."""

import json

import numpy as np
import pytest

from i2j.sensor.checkpoint import read_checkpoint, save_checkpoint, strip_training_state
from i2j.cli import main
from i2j.learn.coupled_map_fit import fit_coupled_map
from i2j.sensor.coupled_map import apply_coupled_map, check_coupled_map
from i2j.errors import CheckpointError, TrainError
from i2j.sensor import WEIGHTS_DIR, JointSensor
from rig.dataset import Dataset


def _coupled_bias(other, own):
    """A smooth error that depends on both joints (rad): what a 1-D value map cannot remove."""
    return 0.08 * np.sin(2.0 * (other - 10.0)) * (own / 5.0) + 0.02 * (own / 5.0) ** 2


def _frames(n, seed):
    rng = np.random.default_rng(seed)
    other = rng.uniform(9.4, 11.2, n)
    truth = rng.uniform(-5.0, 5.0, n)
    own = truth + _coupled_bias(other, truth) + rng.normal(0, 0.004, n)
    return own, other, truth


def test_fit_removes_an_error_that_depends_on_both_joints():
    own, other, truth = _frames(3000, 0)
    m = fit_coupled_map(own, other, truth, other_name="a")
    _, ko, k, c = check_coupled_map(m, ["a", "b"])
    # scored on other frames
    own2, other2, truth2 = _frames(500, 1)
    before = np.sqrt(np.mean((own2 - truth2) ** 2))
    after = np.sqrt(np.mean((apply_coupled_map(own2, other2, ko, k, c) - truth2) ** 2))
    assert before > 0.03 and after < 0.25 * before, (before, after)
    assert m["fit"] == {"frames": 3000, "left_out": 0, "max_error": 0.3, "smooth": 3.0}
    # beyond the knots the correction holds its edge value (no extrapolated slope)
    edge = apply_coupled_map(np.array([k[-1]]), np.array([ko[-1]]), ko, k, c) - k[-1]
    far = apply_coupled_map(np.array([k[-1] + 3.0]), np.array([ko[-1] + 3.0]), ko, k, c) - (k[-1] + 3.0)
    assert far == pytest.approx(edge)


def test_frames_the_picture_cannot_tell_are_left_out():
    own, other, truth = _frames(3000, 2)
    wild = np.arange(0, 3000, 10)  # every tenth frame read 1 rad off (tendon slack)
    own = own.copy()
    own[wild] += 1.0
    m = fit_coupled_map(own, other, truth, other_name="a")
    assert m["fit"]["left_out"] == len(wild)
    _, ko, k, c = check_coupled_map(m, ["a", "b"])
    own2, other2, truth2 = _frames(500, 3)
    assert np.sqrt(np.mean((apply_coupled_map(own2, other2, ko, k, c) - truth2) ** 2)) < 0.015


def test_too_few_frames_or_a_still_other_joint_are_refused():
    own, other, truth = _frames(150, 4)
    with pytest.raises(TrainError, match="need at least 200"):
        fit_coupled_map(own, other, truth, other_name="a")
    own, other, truth = _frames(400, 5)
    with pytest.raises(TrainError, match="does not vary"):
        fit_coupled_map(own, np.full_like(other, 10.0), truth, other_name="a")
    with pytest.raises(TrainError, match="one per frame"):
        fit_coupled_map(own, other[:-1], truth, other_name="a")


@pytest.mark.parametrize("bad, msg", [
    ({"other": "c"}, "does not read"),
    ({"correction": [[0.0, 0.0]]}, "malformed"),
    ({"knots": [1.0, 0.0]}, "malformed"),
    ({"correction": [[0.0, float("nan")], [0.0, 0.0]]}, "malformed"),
    ({"knots": None}, "malformed"),
])
def test_a_damaged_map_is_refused(bad, msg):
    good = {"other": "a", "other_knots": [9.0, 11.0], "knots": [0.0, 1.0], "correction": [[0.0, 0.1], [0.0, -0.1]]}
    check_coupled_map(good, ["a", "b"])
    with pytest.raises(CheckpointError, match=msg):
        check_coupled_map(dict(good, **bad), ["a", "b"], "joint b's coupled_map")


def _without_maps(d):
    return dict(d, calibration={j: {k: v for k, v in c.items() if k != "coupled_map"} for j, c in d["calibration"].items()})


def test_the_shipped_sim_model_serves_its_readings_through_the_maps(tmp_path):
    d = read_checkpoint(WEIGHTS_DIR / "sim.pt")
    assert {"a", "b"} <= {j for j, c in d["calibration"].items() if c.get("coupled_map")}
    assert main(["dataset", "simulate", "--out", str(tmp_path / "few"), "--n", "6", "--seed", "7", "--json"]) == 0
    images = list(Dataset(tmp_path / "few").images())
    with_maps = JointSensor.from_checkpoint(d)
    plain = JointSensor.from_checkpoint(_without_maps(d))
    v1, s1 = with_maps.predict(images)
    v0, s0 = plain.predict(images)
    np.testing.assert_allclose(s1, s0, rtol=0.2)  # σ: the bands of the corrected reading
    for j, name in enumerate(with_maps.joints):
        o, ko, k, c = check_coupled_map(d["calibration"][name]["coupled_map"], with_maps.joints)
        np.testing.assert_allclose(v1[:, j], apply_coupled_map(v0[:, j], v0[:, o], ko, k, c))
    assert not np.allclose(v1, v0)
    # a damaged map in a checkpoint is refused when it is loaded, naming the joint
    d2 = dict(d, calibration=dict(d["calibration"], b=dict(d["calibration"]["b"], coupled_map={"other": "a"})))
    save_checkpoint(tmp_path / "bad.pt", d2)
    with pytest.raises(CheckpointError, match="joint b's coupled_map is malformed"):
        JointSensor.load(tmp_path / "bad.pt")


def test_coupled_map_command_fits_reports_held_out_figures_and_refits_in_place(tmp_path, capsys):
    data = tmp_path / "held-out"
    assert main(["dataset", "simulate", "--out", str(data), "--n", "420", "--seed", "99"]) == 0
    base = tmp_path / "plain.pt"
    save_checkpoint(base, _without_maps(read_checkpoint(WEIGHTS_DIR / "sim.pt")))
    capsys.readouterr()
    out = tmp_path / "coupled.pt"
    assert main(["coupled-map", "--model", str(base), "--data", str(data), "--out", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["truth"] == "true" and rep["frames"] == 420
    for j in ("a", "b"):
        ho = rep["joints"][j]["held_out"]
        assert ho["frames"] == 84 and ho["seen_frames"] > 50
        assert ho["mae_after_seen"] < 1.5 * ho["mae_before_seen"]  # on 84 frames: no worse than noise
    d = read_checkpoint(out)
    assert d["calibration"]["b"]["coupled_map"]["other"] == "a"
    assert d["provenance"]["coupled_map"]["dataset"] == str(data)
    JointSensor.load(out)
    # run on its own output it replaces the maps (fitted on the readings without them), not stacks them
    out2 = tmp_path / "again.pt"
    assert main(["coupled-map", "--model", str(out), "--data", str(data), "--out", str(out2), "--json"]) == 0
    capsys.readouterr()
    for j in ("a", "b"):
        assert read_checkpoint(out2)["calibration"][j]["coupled_map"]["correction"] == d["calibration"][j]["coupled_map"]["correction"]
    # what ships names the data set, not the folder it lay in on this machine
    shipped = strip_training_state(out, tmp_path / "ship.pt")
    assert read_checkpoint(shipped)["provenance"]["coupled_map"]["dataset"] == "held-out"
    # enough frames for the map but too few to hold a fifth back: the map is written, unscored
    assert main(["coupled-map", "--model", str(base), "--data", str(data), "--out", str(tmp_path / "few.pt"),
                 "--range", "0:300", "--joint", "b", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["joints"]["b"]["held_out"] is None and "need at least 200" in rep["joints"]["b"]["not_scored"]
    assert read_checkpoint(tmp_path / "few.pt")["calibration"]["b"]["coupled_map"]["fit"]["frames"] >= 200
    # one joint only, and a joint the model does not read
    assert main(["coupled-map", "--model", str(base), "--data", str(data), "--out", str(tmp_path / "b.pt"),
                 "--joint", "b", "--json"]) == 0
    capsys.readouterr()
    assert set(j for j, c in read_checkpoint(tmp_path / "b.pt")["calibration"].items() if c.get("coupled_map")) == {"b"}
    assert main(["coupled-map", "--model", str(base), "--data", str(data), "--out", str(tmp_path / "c.pt"),
                 "--joint", "c"]) != 0
    assert "need two different joints" in capsys.readouterr().err


def test_the_applied_map_is_the_basis_the_fit_solves_in():
    """apply_coupled_map gathers four corners; the fit works in the dense basis: the same numbers,
    inside the knots, at their edges and beyond them (held at the edge)."""
    from i2j.sensor.coupled_map import basis

    rng = np.random.default_rng(3)
    ko, k = np.sort(rng.uniform(-2, 2, 7)), np.sort(rng.uniform(-3, 1, 9))
    c = rng.normal(0, 0.1, (len(ko), len(k)))
    other = np.concatenate([rng.uniform(-3, 3, 500), ko, [ko[0] - 5, ko[-1] + 5]])
    own = np.concatenate([rng.uniform(-4, 2, 500), k[:7], [k[-1] + 5, k[0] - 5]])
    dense = own + basis(other, own, ko, k) @ c.ravel()
    np.testing.assert_allclose(apply_coupled_map(own, other, ko, k, c), dense, rtol=0, atol=1e-12)
    assert np.isnan(apply_coupled_map(np.array([np.nan]), np.array([0.0]), ko, k, c)).all()
