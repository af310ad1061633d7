"""Slack zones: the visible coordinate, its inversion, and a network trained on it (i2j.sensor.slack)."""

import math

import numpy as np
import pytest

from i2j.errors import CheckpointError, TrainError
from i2j.learn.slack_fit import parse_slack
from i2j.sensor.slack import invert, serve, visible

SIM = [(-math.inf, -3.6), (0.0, 1.75)]


def test_visible_collapses_each_zone_to_a_point_and_shifts_what_lies_beyond():
    q = np.array([-5.0, -3.6, -2.0, -0.1, 0.0, 1.0, 1.75, 3.0])
    assert np.allclose(visible(q, SIM), [-3.6, -3.6, -2.0, -0.1, 0.0, 0.0, 0.0, 1.25])
    # non-decreasing and continuous: a fine sweep never steps by more than its spacing
    sweep = np.linspace(-5.24, 5.24, 5001)
    dv = np.diff(visible(sweep, SIM))
    assert dv.min() >= 0 and dv.max() <= (sweep[1] - sweep[0]) + 1e-12
    assert np.allclose(visible(q, []), q)


def test_parse_slack_reads_specs_and_refuses_bad_ones():
    z = parse_slack(["b=0:1.75,-inf:-3.6"], ["a", "b"])
    assert z == {"b": [(-math.inf, -3.6), (0.0, 1.75)]}
    assert parse_slack(["sim"], ["a", "b"]) == z  # the simulated arm's own zones
    for spec, msg in (("c=0:1", "joint 'c'"), ("b=1:0", "LO < HI"), ("b=0:2,1:3", "overlap"),
                      ("b", "JOINT=LO:HI"), ("b=0-1", "not LO:HI"), ("b=x:1", "two numbers")):
        with pytest.raises(TrainError, match=msg):
            parse_slack([spec], ["a", "b"])


def test_invert_gives_the_shifted_reading_away_from_a_zone_and_the_zone_at_its_point():
    span = (-5.24, 5.24)
    # outside the zones the reading comes back shifted, with the reading's own σ
    q, s = invert(np.array([-2.0, 1.25, 3.0]), np.array([0.03, 0.03, 0.03]), SIM, span)
    assert np.allclose(q, [-2.0, 3.0, 4.75], atol=2e-3) and np.allclose(s, 0.03, atol=3e-3)
    # at the point of the zone 0…1.75 the joint can be anywhere in it: its mean, σ ≈ width/√12
    q, s = invert(np.array([0.0]), np.array([0.01]), SIM, span)
    assert q[0] == pytest.approx(0.875, abs=0.02) and s[0] == pytest.approx(1.75 / math.sqrt(12), rel=0.1)
    # the lower zone runs to the end of the span: −5.24…−3.6
    q, s = invert(np.array([-3.6]), np.array([0.01]), SIM, span)
    assert q[0] == pytest.approx((-5.24 - 3.6) / 2, abs=0.02)
    # in between, q moves without a jump as the reading walks across the point
    qs, _ = invert(np.linspace(-0.2, 0.2, 81), np.full(81, 0.05), SIM, span)
    assert np.all(np.diff(qs) > 0) and np.diff(qs).max() < 0.2


def test_serve_applies_the_map_in_the_visible_coordinate_then_inverts():
    cal = {"zones": [list(z) for z in SIM], "span": [-5.24, 5.24], "sigma_scale_v": 2.0,
           "value_map": {"x": [-4.0, 4.0], "y": [-3.6, 3.6]}}  # the network read v 10 % too wide
    q, s = serve(np.array([-2.0 / 0.9, 1.25 / 0.9]), np.array([0.01, 0.01]), cal)
    assert np.allclose(q, [-2.0, 3.0], atol=5e-3) and np.allclose(s, 0.02, atol=3e-3)


def test_training_with_slack_zones_serves_the_joint_and_refuses_what_cannot_work(tmp_path):
    from i2j.learn.adapt import adapt_checkpoint
    from i2j.sensor.checkpoint import load_checkpoint, save_checkpoint
    from i2j.sensor import JointSensor
    from i2j.learn.train import TrainConfig, train
    from net_helpers import make_bar_dataset
    from rig.dataset import Dataset
    from test_train import SMALL

    ds = Dataset(make_bar_dataset(tmp_path / "bars", n=64))
    zones = {"b": [[0.2, 0.5]]}
    with pytest.raises(TrainError, match="--value-map"):
        train(ds, range(40), range(40, 64), TrainConfig.from_preset("default", epochs=1, slack=zones, **SMALL), None,
              progress=False)
    cfg = TrainConfig.from_preset("default", epochs=4, seed=0, jitter=0.0, value_map=4, slack=zones, **SMALL)
    res = train(ds, range(40), range(40, 64), cfg, tmp_path / "m.pt", progress=False)
    _, d = load_checkpoint(tmp_path / "m.pt")
    c = d["calibration"]["b"]["slack"]
    assert c["zones"] == [[0.2, 0.5]] and "value_map" not in d["calibration"]["b"]
    assert c["zone_weight"] in (1.0, 0.3, 0.1, 0.03, 0.01)
    assert "slack" not in d["calibration"]["a"] and "value_map" in d["calibration"]["a"]
    # the network's own output is the visible coordinate; the sensor serves the joint
    imgs = [ds.image(i) for i in range(40, 64)]
    v, s = res.sensor.predict(imgs)
    assert res.sensor.blind_zones == {"b": [(0.2, 0.5)]}  # what a loop must not expect to see
    raw = dict(d, calibration={j: {k: x for k, x in cc.items() if k not in ("slack", "sigma_bins")}
                               for j, cc in d["calibration"].items()})
    raw["calibration"]["b"]["sigma_scale"] = 1.0
    vr, sr = JointSensor.from_checkpoint(raw).predict(imgs)
    assert JointSensor.from_checkpoint(raw).blind_zones == {}
    q, sq = serve(vr[:, 1], sr[:, 1], c)
    assert np.allclose(v[:, 1], q, atol=1e-6)
    assert np.allclose(s[:, 1], np.maximum(sq * d["calibration"]["b"]["sigma_scale"], d["calibration"]["b"]["sigma_floor"]),
                       rtol=1e-5)
    # an adaptation would fit its line on the visible coordinate: refused
    with pytest.raises(TrainError, match="slack zones"):
        adapt_checkpoint(str(tmp_path / "m.pt"), ds, range(40, 50), tmp_path / "ad.pt")
    d["calibration"]["b"]["slack"] = {"zones": [], "span": [0, 1]}
    save_checkpoint(tmp_path / "bad.pt", d)
    with pytest.raises(CheckpointError, match="slack"):
        JointSensor.load(tmp_path / "bad.pt")


def test_a_smaller_zone_weight_keeps_readings_near_a_zone_outside_and_is_chosen_honestly():
    from i2j.learn.slack_fit import ZONE_COVER, ZONE_WEIGHTS, choose_zone_weight

    span = (-5.24, 5.24)
    # a reading 0.06 rad below the zone's point (σ 0.03): the flat prior pulls it into the zone
    q1, _ = invert(np.array([-0.06]), np.array([0.03]), SIM, span)
    q3, s3 = invert(np.array([-0.06]), np.array([0.03]), SIM, span, zone_weight=0.03)
    assert q1[0] > q3[0] and abs(q3[0] + 0.06) < abs(q1[0] + 0.06)
    # a reading at the point still reads the zone, with a σ as wide as the zone
    q0, s0 = invert(np.array([0.0]), np.array([0.03]), SIM, span, zone_weight=0.03)
    assert 0.0 < q0[0] < 1.75 and s0[0] > 0.3
    # chosen on held-out readings: the smallest weight whose zone readings keep 2σ honest
    rng = np.random.default_rng(0)
    truth = np.concatenate([rng.uniform(-3.5, -0.1, 150), rng.uniform(1.85, 5.0, 150), rng.uniform(0.0, 1.75, 100)])
    s_v = np.full(truth.size, 0.03)
    v = visible(truth, SIM) + rng.normal(0, 0.03, truth.size)
    w, cover = choose_zone_weight(v, s_v, truth, SIM, span)
    assert w in ZONE_WEIGHTS and cover >= ZONE_COVER
    inside = (truth > 0) & (truth < 1.75)
    if w != ZONE_WEIGHTS[-1]:  # the next smaller weight would have broken the zone's σ
        smaller = ZONE_WEIGHTS[ZONE_WEIGHTS.index(w) + 1]
        q, sq = invert(v[inside], s_v[inside], SIM, span, zone_weight=smaller)
        assert np.mean(np.abs(q - truth[inside]) <= 2 * sq) < ZONE_COVER
    assert choose_zone_weight(v[~inside], s_v[~inside], truth[~inside], SIM, span) == (1.0, None)
    cal = {"zones": [list(z) for z in SIM], "span": list(span), "sigma_scale_v": 1.0,
           "value_map": {"x": [-4.0, 4.0], "y": [-4.0, 4.0]}, "zone_weight": 0.0}
    from i2j.sensor.slack import check_slack_calibration

    with pytest.raises(CheckpointError, match="zone_weight"):
        check_slack_calibration(cal, "test")


def test_resume_refuses_other_slack_zones(tmp_path):
    from i2j.learn.train import TrainConfig, train
    from net_helpers import make_bar_dataset
    from rig.dataset import Dataset
    from test_train import SMALL

    ds = Dataset(make_bar_dataset(tmp_path / "bars", n=56))
    cfg = TrainConfig.from_preset("default", epochs=2, seed=0, jitter=0.0, value_map=4, slack={"b": [[0.2, 0.5]]},
                                  **SMALL)
    train(ds, range(30), range(30, 56), cfg, tmp_path / "m.pt", progress=False, stop_after=1)
    other = TrainConfig.from_preset("default", epochs=2, seed=0, jitter=0.0, value_map=4, slack={"b": [[0.1, 0.5]]},
                                    **SMALL)
    with pytest.raises(TrainError, match="slack zones"):
        train(ds, range(30), range(30, 56), other, tmp_path / "m.pt", progress=False, resume=True)
    res = train(ds, range(30), range(30, 56), cfg, tmp_path / "m.pt", progress=False, resume=True)
    assert len(res.history) == 2


def test_the_posterior_is_the_normalised_weights_mean_and_spread():
    """slack._posterior (worked in place, normalised through the sums) against the formula written
    plainly, with and without a prior, for readings inside, beside and far from the zones."""
    from i2j.sensor.slack import _grid, _posterior

    rng = np.random.default_rng(4)
    v = np.concatenate([rng.uniform(-6, 4, 300), [-3.6, 0.0, 30.0]])
    s = np.concatenate([np.exp(rng.normal(-3, 1, 300)), [1e-9, 0.5, 0.05]])
    for weight in (1.0, 0.3):
        q, vq, logprior = _grid(SIM, (-6.0, 3.0), 2048, weight)
        logl = -0.5 * ((v[:, None] - vq[None, :]) / np.maximum(s, 1e-6)[:, None]) ** 2
        if logprior is not None:
            logl = logl + logprior[None, :]
        w = np.exp(logl - logl.max(axis=1, keepdims=True))
        w /= w.sum(axis=1, keepdims=True)
        mean = w @ q
        sd = np.sqrt(np.maximum(w @ (q * q) - mean * mean, 0.0) + ((q[-1] - q[0]) / len(q)) ** 2)
        for q2 in (None, q * q):
            m, sg = _posterior(v, s, q, vq, logprior, q2)
            np.testing.assert_allclose(m, mean, rtol=0, atol=1e-12)
            np.testing.assert_allclose(sg, sd, rtol=1e-9, atol=1e-12)
