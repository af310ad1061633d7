"""The nearest-neighbour reader (i2j.sensor.knn, i2j.learn.knn_fit) and the rolling-origin backtest
(i2j.evaluate.backtest).

Synthetic photographs: a bright bar whose angle is the joint b, on a noisy background; the
rig's drift is an offset added to the labels from some sample on. One test reads the real
photographs (the baseline's figures of issue 16) and skips where they are absent.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from i2j.evaluate.backtest import (KEYS, CachedImages, Recipe, backtest, baseline, check_origins, knn_recipe, meets_targets,
                                   over_seeds, ratios, table)
from i2j.learn.knn_fit import adapt_knn, dedrift_labels, fit_knn, fit_sigma, running_mean
from i2j.sensor.knn import KnnFeatures, feature, features, knn_values, neighbours


def bar_image(b: float, seed: int, w: int = 96, h: int = 72) -> np.ndarray:
    """A BGR frame whose bar points at angle b/2 (rad) from the frame's lower middle."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 40, (h, w, 3), dtype=np.uint8)
    c = (w // 2, h - 4)
    tip = (int(c[0] + 0.8 * h * np.sin(b / 2)), int(c[1] - 0.8 * h * np.cos(b / 2)))
    cv2.line(img, c, tip, (255, 255, 255), 5)
    return img


class SynthDataset:
    """An in-memory data set of bar images: joints a (constant) and b; ``drift`` rad is added
    to b's label from sample ``jump`` on (the image is unchanged: the rig's map moved)."""

    def __init__(self, n: int = 300, seed: int = 0, jump: int | None = None, drift: float = 0.0) -> None:
        rng = np.random.default_rng(seed)
        self.b_seen = rng.uniform(-2.5, 2.5, n)
        b = self.b_seen.copy()
        if jump is not None:
            b[jump:] += drift
        self._labels = np.stack([np.full(n, 1.5), b], 1)
        self.joints = ["a", "b"]
        self.root = None
        self.seed = seed

    def __len__(self) -> int:
        return len(self._labels)

    def labels(self, true: bool = False) -> np.ndarray:
        return self._labels.copy()

    def image(self, i: int) -> np.ndarray:
        return bar_image(self.b_seen[i], self.seed * 100_000 + int(i))


# -- the reader ----------------------------------------------------------------------------


def test_feature_is_zero_mean_unit_norm_of_the_crop():
    img = bar_image(1.0, 0)
    f = feature(img)
    assert f.shape == (32 * 24,)
    assert abs(float(f.mean())) < 1e-5 and abs(float(np.linalg.norm(f)) - 1.0) < 1e-5
    # the crop is honoured: a change outside it leaves the feature alone, inside it does not
    other = img.copy()
    other[:, : int(0.25 * img.shape[1]) - 1] = 255
    np.testing.assert_allclose(feature(other), f, atol=1e-6)
    other[:, -5:] = 255
    assert np.abs(feature(other) - f).max() > 1e-3
    g = feature(img, KnnFeatures(size=(16, 12), kind="pixel+grad"))
    assert g.shape == (16 * 12 * 3,)


def test_feature_refuses_a_bad_crop_and_image():
    with pytest.raises(ValueError, match="crop"):
        KnnFeatures(crop=(0.5, 0, 0.4, 1))
    with pytest.raises(ValueError, match="kind"):
        KnnFeatures(kind="hog")
    with pytest.raises(ValueError, match="image of shape"):
        feature(np.zeros((4,), np.uint8))


def test_neighbours_are_the_nearest_and_leave_one_out_skips_self():
    train = np.array([[0.0], [1.0], [2.0], [10.0]], np.float32)
    idx, dist = neighbours(train, np.array([[1.2]], np.float32), 2)
    assert list(idx[0]) == [1, 2]
    np.testing.assert_allclose(dist[0], [0.2, 0.8], atol=1e-5)
    idx, _ = neighbours(train, train, 1, exclude_self=True)
    assert list(idx[:, 0]) == [1, 0, 1, 2]
    v, spread = knn_values(np.array([[0.0], [2.0], [4.0], [6.0]]), np.array([[0, 1]]), np.ones((1, 2)))
    assert v[0, 0] == pytest.approx(1.0) and spread[0, 0] == pytest.approx(1.0)


def test_a_trimmed_distance_ignores_an_occluded_part():
    rng = np.random.default_rng(2)
    train = rng.normal(0, 1, (20, 100)).astype(np.float32)
    query = train[[7]] + rng.normal(0, 0.05, (1, 100)).astype(np.float32)
    query[0, :8] = 30.0  # an occluder over 8 % of the features
    plain, _ = neighbours(train, query, 1)
    trimmed, dist = neighbours(train, query, 1, trim=0.1)
    assert plain[0, 0] != 7  # the occluder picks the plain distance's neighbour; the trimmed one is not fooled
    assert trimmed[0, 0] == 7 and dist[0, 0] < 1.0
    # trimming leaves the ranking of an unoccluded query alone
    clean = train[[3]] + rng.normal(0, 0.05, (1, 100)).astype(np.float32)
    assert neighbours(train, clean, 3, trim=0.1)[0][0, 0] == neighbours(train, clean, 3)[0][0, 0] == 3
    with pytest.raises(ValueError, match="trim"):
        neighbours(train, query, 1, trim=1.0)


def test_fit_sigma_holds_its_target_share():
    rng = np.random.default_rng(1)
    spread = rng.uniform(0.05, 0.5, 400)
    err = rng.normal(0, 1, 400) * spread
    scale, floor = fit_sigma(err, spread, 0.95)
    sigma = scale * np.sqrt(spread ** 2 + floor ** 2)
    assert np.mean(np.abs(err) <= 2 * sigma) >= 0.95
    assert np.mean(np.abs(err) <= 2 * sigma * 0.8) < 0.95  # and it is no wider than needed


def test_reader_reads_the_bar_and_level_corrects_a_drift():
    ds = SynthDataset(240, seed=3, jump=180, drift=0.6)
    F = features([ds.image(i) for i in range(len(ds))])
    Y = ds.labels()
    plain = fit_knn(F[100:200], Y[100:200])
    v, s = plain.predict([ds.image(i) for i in range(200, 240)])
    assert v.shape == s.shape == (40, 2)
    err_plain = np.abs(v[:, 1] - Y[200:240, 1]).mean()
    leveled = fit_knn(F[100:200], Y[100:200], level=5)
    v2, _ = leveled.predict([ds.image(i) for i in range(200, 240)])
    err_level = np.abs(v2[:, 1] - Y[200:240, 1]).mean()
    assert err_level < 0.6 * err_plain  # the newest 5 a side saw the drift
    # without drift the bar is read to about the spacing of the bank
    clean = SynthDataset(240, seed=4)
    Fc = features([clean.image(i) for i in range(240)])
    vc, _ = fit_knn(Fc[:200], clean.labels()[:200]).read(Fc[200:])
    assert np.abs(vc[:, 1] - clean.labels()[200:, 1]).mean() < 0.15
    np.testing.assert_allclose(vc[:, 0], 1.5)  # a constant joint reads its constant


def test_dedrift_moves_old_labels_to_the_newest_state():
    ds = SynthDataset(200, seed=8, jump=100, drift=0.5)
    F = features([ds.image(i) for i in range(200)])
    Y = ds.labels()
    moved = dedrift_labels(F, Y, 3, "uniform", 8, np.median(Y, 0))
    # the labels before the jump now carry it (about +0.5), those after are about unchanged
    assert abs(np.median(moved[20:80, 1] - Y[20:80, 1]) - 0.5) < 0.15
    assert abs(np.median(moved[120:, 1] - Y[120:, 1])) < 0.1
    np.testing.assert_allclose(moved[:, 0], Y[:, 0])  # a constant joint has no drift
    np.testing.assert_allclose(running_mean(np.array([0.0, 0, 3, 3]), 3), [1, 1, 2, 2])


def test_adapt_knn_moves_the_bank_to_the_new_frames_state():
    ds = SynthDataset(260, seed=9, jump=200, drift=-0.7)
    F = features([ds.image(i) for i in range(260)])
    Y = ds.labels()
    old = fit_knn(F[100:200], Y[100:200])
    new = adapt_knn(old, F[200:220], Y[200:220])
    assert new.bank.shape[0] == 120
    v_old, _ = old.read(F[220:])
    v_new, s_new = new.read(F[220:])
    e_old = np.abs(v_old[:, 1] - Y[220:, 1]).mean()
    e_new = np.abs(v_new[:, 1] - Y[220:, 1]).mean()
    assert e_old > 0.5 and e_new < 0.4 * e_old
    assert np.all(new.scale >= old.scale) and np.all(s_new > 0)


# -- the backtest --------------------------------------------------------------------------


def test_backtest_scores_the_next_block_only_with_samples_before_the_origin():
    ds = CachedImages(SynthDataset(260, seed=5))
    seen = []

    class Constant:
        def __init__(self, value):
            self.value = value

        def predict(self, images):
            n = len(images)
            return np.tile(self.value, (n, 1)), np.ones((n, 2))

    def fit(d, train_idx):
        seen.append(list(train_idx))
        return Constant(d.labels()[train_idx].mean(0))

    res = backtest(ds, Recipe("mean", fit), origins=(100, 200), horizon=50)
    assert [s[-1] for s in seen] == [99, 199] and seen[0][0] == 0
    assert [p["test"] for p in res["origins"]] == [[100, 150], [200, 250]]
    y = ds.labels()[100:150, 1]
    assert res["origins"][0]["joints"]["b"]["mae"] == pytest.approx(np.abs(ds.labels()[:100, 1].mean() - y).mean())
    assert res["mean"]["b"]["mae"] == pytest.approx(np.mean([p["joints"]["b"]["mae"] for p in res["origins"]]))


def test_backtest_adapts_on_the_first_frames_and_scores_the_rest():
    ds = CachedImages(SynthDataset(300, seed=6, jump=200, drift=0.8))
    res = backtest(ds, knn_recipe(window=100, shift=True), origins=(200,), horizon=100, adapt=20)
    p = res["origins"][0]
    assert p["adapt"] == [200, 220] and p["test"] == [220, 300] and p["joints"]["b"]["count"] == 80
    # the same reader unadapted, on the same 80 frames: the 20 new frames carried the drift
    old = knn_recipe(window=100).fit(ds, list(range(200)))
    v, _ = old.predict([ds.image(i) for i in range(220, 300)])
    unadapted = np.abs(v[:, 1] - ds.labels()[220:300, 1]).mean()
    assert unadapted > 0.6 and p["joints"]["b"]["mae"] < 0.4 * unadapted
    with pytest.raises(ValueError, match="does not adapt"):
        backtest(ds, Recipe("no adapt", knn_recipe().fit), origins=(200,), adapt=20)


def test_ratios_table_and_targets():
    ds = CachedImages(SynthDataset(260, seed=7, jump=130, drift=0.7))
    base = backtest(ds, knn_recipe(), origins=(150, 200), horizon=50)
    better = backtest(ds, knn_recipe(level=5, name="leveled"), origins=(150, 200), horizon=50)
    assert ratios(base, base) == [1.0, 1.0]
    r = ratios(better, base)
    assert r[0] < 0.85
    md = table([base, better], base)
    assert md.count("\n") == 1 + 2 * 3 and "leveled" in md and "| 150 |" in md
    t = meets_targets(base, base)
    assert t["ratio_ok"] is False and t["worst_ratio"] == 1.0
    other = backtest(ds, knn_recipe(), origins=(150,), horizon=50)
    with pytest.raises(ValueError, match="differ"):
        ratios(other, base)


def test_over_seeds_is_the_mean_of_each_seeds_figures_clean_and_perturbed():
    ds = CachedImages(SynthDataset(260, seed=5))

    class Offset:
        def __init__(self, value):
            self.value = value

        def predict(self, images):
            n = len(images)
            return np.tile(self.value, (n, 1)), np.full((n, 2), 0.1)

    def recipe(offset):
        return Recipe("offset", lambda d, idx: Offset(d.labels()[idx].mean(0) + offset))

    runs = [backtest(ds, recipe(o), origins=(100, 200), horizon=50, perturb=("gaussian",)) for o in (0.0, 0.3)]
    both = over_seeds(runs, [7, 8])
    assert both["seeds"] == [7, 8] and [p["origin"] for p in both["origins"]] == [100, 200]
    for i, p in enumerate(both["origins"]):
        maes = [r["origins"][i]["joints"]["b"]["mae"] for r in runs]
        assert p["seed_mae"]["b"] == maes and p["joints"]["b"]["mae"] == pytest.approx(np.mean(maes))
        assert p["joints"]["b"]["cover_2s"] == pytest.approx(np.mean([r["origins"][i]["joints"]["b"]["cover_2s"]
                                                                       for r in runs]))
        assert p["perturbed"]["gaussian"]["b"]["mae"] == pytest.approx(
            np.mean([r["origins"][i]["perturbed"]["gaussian"]["b"]["mae"] for r in runs]))
    assert both["mean"]["b"]["mae"] == pytest.approx(np.mean([r["mean"]["b"]["mae"] for r in runs]))
    assert "gaussian" in both["mean_perturbed"]
    from i2j.evaluate.backtest_report import markdown, summary

    md = markdown(both, runs[0], ["b"])  # the first seed's run stands in for the baseline
    assert "| b: origin | seed 7 | seed 8 | mean | max − min |" in md
    row = next(line for line in md.splitlines() if line.startswith("| 100 |") and "(1.00)" in line)
    m = both["origins"][0]["seed_mae"]["b"]
    assert f"{max(m) - min(m):.3f} |" in row
    assert summary(both, runs[0], ["b"])["seeds"] == [7, 8]
    with pytest.raises(ValueError, match="one result per seed"):
        over_seeds(runs, [7])
    with pytest.raises(ValueError, match="different protocols"):
        over_seeds([runs[0], backtest(ds, recipe(0.0), origins=(100,), horizon=50)], [7, 8])


def test_origins_are_checked():
    with pytest.raises(ValueError, match="origin 0"):
        check_origins([0], 100, 10, 0)
    with pytest.raises(ValueError, match="origin 95"):
        check_origins([95], 100, 10, 10)
    with pytest.raises(ValueError, match="at least one origin"):
        check_origins([], 100, 10, 0)
    assert check_origins(["50"], 100, 10, 0) == [50]


@pytest.mark.real_data
def test_baseline_reproduces_the_issue_figures(ccr_real):
    """3-NN over the newest 100 → the next 100 on joint b: 0.83, 0.27, 0.57 (issue 16)."""
    from rig.dataset import Dataset

    res = backtest(CachedImages(Dataset(ccr_real)), baseline(), origins=(500, 600, 700))
    mae = [p["joints"]["b"]["mae"] for p in res["origins"]]
    np.testing.assert_allclose(mae, [0.83, 0.27, 0.57], atol=0.006)


def test_draws_pool_each_draw_of_a_perturbation_and_draw_0_is_the_single_draw():
    ds = CachedImages(SynthDataset(200, seed=6))
    recipe = knn_recipe()
    one = backtest(ds, recipe, origins=(120,), horizon=40, perturb=("occlusion",))
    three = backtest(ds, recipe, origins=(120,), horizon=40, perturb=("occlusion",), draws=3)
    p1, p3 = one["origins"][0], three["origins"][0]
    assert p3["joints"] == p1["joints"] and p3["draws"] == 3 and p1["draws"] == 1  # the clean reading is read once
    # the pooled MAE is the mean of the three draws' own MAEs (each draw d seeded (d, k, i))
    from i2j.perturb import PERTURBATIONS, perturb as apply

    k, idx = PERTURBATIONS.index("occlusion"), list(range(120, 160))
    reader = recipe.fit(ds, list(range(120)))
    truth = ds.labels()[idx, 1]
    maes = [np.abs(reader.predict([apply(ds.image(i), "occlusion", np.random.default_rng([d, k, i])) for i in idx])[0][:, 1]
                   - truth).mean() for d in range(3)]
    assert p1["perturbed"]["occlusion"]["b"]["mae"] == pytest.approx(maes[0])
    assert p3["perturbed"]["occlusion"]["b"]["mae"] == pytest.approx(np.mean(maes))
    assert len(set(np.round(maes, 9))) > 1  # the draws differ: the square lands elsewhere
    with pytest.raises(ValueError, match="draws 0"):
        backtest(ds, recipe, origins=(120,), horizon=40, perturb=("occlusion",), draws=0)
    with pytest.raises(ValueError, match="needs perturbations"):
        backtest(ds, recipe, origins=(120,), horizon=40, draws=2)
    # the count travels with the result, through the seeds' mean, into the summary; mixed counts are refused
    assert three["draws"] == 3 and over_seeds([three, three], [0, 1])["draws"] == 3
    with pytest.raises(ValueError, match="draws"):
        over_seeds([one, three], [0, 1])
    from i2j.evaluate.backtest_report import summary

    assert summary(three, one, ["a", "b"])["draws"] == 3


def test_a_perturbation_without_randomness_is_read_once_whatever_the_draws():
    ds = CachedImages(SynthDataset(160, seed=7))
    from types import SimpleNamespace

    calls, recipe = [], knn_recipe()

    def counting(d, idx):  # the kNN reader, each predict call counted
        reader = recipe.fit(d, idx)
        return SimpleNamespace(predict=lambda images: (calls.append(len(images)), reader.predict(images))[1])

    counted = Recipe("counted", counting)
    one = backtest(ds, counted, origins=(120,), horizon=40, perturb=("gamma_0.2",))
    calls.clear()
    four = backtest(ds, counted, origins=(120,), horizon=40, perturb=("gamma_0.2",), draws=4)
    assert len(calls) == 2  # clean once, the gamma change once (not four times)
    for j in ("a", "b"):  # the same figures (a count of samples, if any, is four times the reads)
        f4, f1 = four["origins"][0]["perturbed"]["gamma_0.2"][j], one["origins"][0]["perturbed"]["gamma_0.2"][j]
        assert {k: f4[k] for k in KEYS} == pytest.approx({k: f1[k] for k in KEYS})
