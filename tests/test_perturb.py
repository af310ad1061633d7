"""The paper's perturbations: statistics, scaling, determinism, and refusals."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import make_image
from i2j.perturb import (
    PARAMS,
    PERTURBATIONS,
    PerturbationError,
    gamma_table,
    occlusion_side,
    parse_names,
    perturb,
)


def grey(w=480, h=330, v=128):
    return np.full((h, w, 3), v, np.uint8)


def test_names_are_the_contract():
    assert PERTURBATIONS == ("gaussian", "speckle", "impulse", "gamma_0.2", "gamma_2", "occlusion")


def test_gaussian_is_variance_001_on_the_unit_scale():
    out = perturb(grey(), "gaussian", np.random.default_rng(1)).astype(float)
    d = out - 128
    assert abs(d.mean()) < 0.2
    assert d.std() == pytest.approx(0.1 * 255, rel=0.01)  # σ = sqrt(0.01) on [0, 1]
    # the literal "σ 0.01" reading stays available
    d2 = perturb(grey(), "gaussian", np.random.default_rng(1), var=1e-4).astype(float) - 128
    assert d2.std() == pytest.approx(0.01 * 255, rel=0.03)


def test_speckle_scales_with_intensity():
    for v in (40, 200):
        d = perturb(grey(v=v), "speckle", np.random.default_rng(2)).astype(float) - v
        assert d.std() == pytest.approx(0.1 * v, rel=0.02)
    black = perturb(grey(v=0), "speckle", np.random.default_rng(2))
    assert not black.any()  # multiplicative: black stays black


def test_impulse_hits_one_percent_of_pixels_half_salt_half_pepper():
    img = grey(1080, 720)
    out = perturb(img, "impulse", np.random.default_rng(3))
    changed = (out != img).any(axis=2)
    share = changed.mean()
    assert share == pytest.approx(0.01, rel=0.05)
    salt = (out == 255).all(axis=2).mean()
    pepper = (out == 0).all(axis=2).mean()
    assert salt == pytest.approx(0.005, rel=0.1) and pepper == pytest.approx(0.005, rel=0.1)
    # whole pixels, never single channels
    assert np.array_equal(changed, (out == 255).all(axis=2) | (out == 0).all(axis=2))


def test_gamma_maps_known_values():
    img = np.array([[[0, 64, 128], [191, 255, 255]]], np.uint8)
    # publisher's table: floor(255 * (i/255) ** (1/gamma))
    assert perturb(img, "gamma_2", np.random.default_rng(0)).tolist() == [[[0, 127, 180], [220, 255, 255]]]
    assert perturb(img, "gamma_0.2", np.random.default_rng(0)).tolist() == [[[0, 0, 8], [60, 255, 255]]]
    t = gamma_table(2.0)
    assert t.dtype == np.uint8 and t.shape == (256,) and np.all(np.diff(t.astype(int)) >= 0)


@pytest.mark.parametrize("w,h,side", [(1080, 720, 200), (480, 330, 90)])
def test_occlusion_square_scaled_to_the_image(w, h, side):
    assert occlusion_side(w, h) == side
    assert side == round(200 * np.sqrt(w * h / (1080 * 720)))
    # a flat image in a colour the square cannot take with overwhelming odds: count the square
    for seed in range(5):
        img = grey(w, h, 7)
        out = perturb(img, "occlusion", np.random.default_rng(seed))
        diff = (out != img).any(axis=2)
        ys, xs = np.nonzero(diff)
        if len(ys) == 0:
            continue  # the random colour was (7,7,7)
        assert diff.sum() == side * side
        assert ys.max() - ys.min() + 1 == side and xs.max() - xs.min() + 1 == side
        colours = out[diff]
        assert (colours == colours[0]).all()  # one colour


def test_occlusion_positions_cover_the_image():
    img = grey(64, 48, 7)
    corners = set()
    for seed in range(200):
        out = perturb(img, "occlusion", np.random.default_rng(seed))
        ys, xs = np.nonzero((out != img).any(axis=2))
        if len(ys):
            corners.add((xs.min(), ys.min()))
    assert len(corners) > 50


@pytest.mark.parametrize("name", PERTURBATIONS)
def test_deterministic_uint8_and_input_untouched(name):
    img = make_image(5, 96, 64)
    before = img.copy()
    a = perturb(img, name, np.random.default_rng(42))
    b = perturb(img, name, np.random.default_rng(42))
    assert a.dtype == np.uint8 and a.shape == img.shape
    assert np.array_equal(a, b)
    assert np.array_equal(img, before)
    if name not in ("gamma_0.2", "gamma_2"):  # the random ones change with the seed
        c = perturb(img, name, np.random.default_rng(43))
        assert not np.array_equal(a, c)


def test_refusals_name_the_problem():
    rng = np.random.default_rng(0)
    img = make_image(0, 32, 24)
    with pytest.raises(PerturbationError, match="unknown perturbation 'blur'"):
        perturb(img, "blur", rng)
    with pytest.raises(PerturbationError, match="dtype float"):
        perturb(img.astype(np.float32) / 255, "gaussian", rng)
    with pytest.raises(PerturbationError, match=r"shape \(24, 32\)"):
        perturb(img[:, :, 0], "gaussian", rng)
    with pytest.raises(PerturbationError, match="numpy array"):
        perturb(img.tolist(), "gaussian", rng)
    with pytest.raises(PerturbationError, match="Generator"):
        perturb(img, "gaussian", 0)
    with pytest.raises(PerturbationError, match="takes var"):
        perturb(img, "gaussian", rng, sigma=0.1)
    assert PerturbationError.exit_code == 2


def test_parse_names():
    assert parse_names("all") == list(PERTURBATIONS)
    assert parse_names("impulse, gamma_2") == ["impulse", "gamma_2"]
    assert parse_names(None) == []
    with pytest.raises(PerturbationError, match="unknown perturbation 'noise'"):
        parse_names("gaussian,noise")
    assert set(PARAMS) == set(PERTURBATIONS)
