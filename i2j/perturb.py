"""The paper's image perturbations, as training augmentations and as test conditions.

Each perturbation takes a BGR ``uint8`` image ``[H, W, 3]`` and a ``numpy.random.Generator`` and
returns a new BGR ``uint8`` image of the same shape; the same generator state gives the same
image. The input is never modified.

The paper (CRV 2024) names Gaussian noise "0.01", speckle noise, impulse noise (p 0.01), gamma
0.2 and 2 and 200-pixel square occlusions. Where the text leaves a convention open, we follow what
the publisher's own code does (its notebook that synthesises the perturbed test sets), which also
matches the defaults of ``skimage.util.random_noise`` and MATLAB's ``imnoise``:

- ``gaussian``: additive, ``out = img + n``, n ~ N(0, var) on the [0, 1] scale with **var = 0.01**
  (σ = 0.1, i.e. 25.5 grey levels), independently per pixel and channel; rounded and clipped to
  0…255. The paper's "0.01" is the variance: the publisher's code writes ``var = 1e-2`` and draws
  with ``sigma = var ** 0.5``, as skimage (``var`` default 0.01) and ``imnoise`` do. A reader of
  "σ 0.01" literally gets 2.55 grey levels, below the JPEG noise of the photographs; that reading
  is ``perturb(img, "gaussian", rng, var=1e-4)``.
- ``speckle``: multiplicative, ``out = img + img · n``, n ~ N(0, var), **var = 0.01** (σ = 0.1),
  per pixel and channel, rounded and clipped (skimage's ``speckle`` and the publisher's code; both
  draw n Gaussian, although older skimage docs said "uniform").
- ``impulse``: salt and pepper on **whole pixels** with probability **p = 0.01**: a pixel turns
  black (all channels 0) with p/2 and white (all 255) with p/2, as the publisher's ``sp_noise``.
  (skimage's ``s&p`` with ``amount`` flips channels one by one instead, which gives coloured
  specks; we follow the paper's code.)
- ``gamma_0.2``, ``gamma_2``: the publisher's ``adjust_gamma`` lookup table,
  ``out = floor(255 · (img / 255) ** (1 / γ))``. Note the exponent is **1/γ**: γ = 0.2 darkens
  (``img ** 5``), γ = 2 brightens (``img ** 0.5``); the floor is NumPy's ``astype(uint8)``.
- ``occlusion``: one square of one random colour (each channel uniform in 0…255), its top-left
  corner uniform over the positions that keep it inside the image (``randint(0, W - s)``, as the
  publisher's ``place_cube_random_location``). Its side is 200 px at the paper's 1080 × 720 camera,
  scaled so that it covers the same share of any image: ``s = round(200 · sqrt(W·H / (1080·720)))``
  (90 px at 480 × 330; the square covers 5.1 % of the image).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from rig.errors import I2JError

PAPER_SIZE = (1080, 720)  # (w, h) of the paper's camera, to which the occlusion side refers
PAPER_OCCLUSION_PX = 200

# Parameters of each named perturbation (the paper's values; see the module docstring).
PARAMS: dict[str, dict[str, float]] = {
    "gaussian": {"var": 0.01},
    "speckle": {"var": 0.01},
    "impulse": {"p": 0.01},
    "gamma_0.2": {"gamma": 0.2},
    "gamma_2": {"gamma": 2.0},
    "occlusion": {"side_at_1080x720": float(PAPER_OCCLUSION_PX)},
}

PERTURBATIONS: tuple[str, ...] = tuple(PARAMS)


class PerturbationError(I2JError, ValueError):
    """An unknown perturbation name, a bad parameter, or an image that is not BGR uint8 [H, W, 3]."""

    exit_code = 2


def check_image(image: np.ndarray, what: str = "image") -> None:
    """Refuse anything but a BGR ``uint8`` array of shape ``[H, W, 3]`` with H, W ≥ 1."""
    if not isinstance(image, np.ndarray):
        raise PerturbationError(f"{what} must be a numpy array (BGR uint8 [H, W, 3]), not {type(image).__name__}")
    if image.dtype != np.uint8:
        raise PerturbationError(
            f"{what} has dtype {image.dtype}; expected uint8 (0…255). Convert it first, "
            f"e.g. np.clip(x * 255, 0, 255).astype(np.uint8) for a [0, 1] float image"
        )
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
        raise PerturbationError(
            f"{what} has shape {image.shape}; expected [H, W, 3] (BGR). "
            f"For a grey image use cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)"
        )


def occlusion_side(width: int, height: int, side_at_1080x720: float = PAPER_OCCLUSION_PX) -> int:
    """Side in px of the paper's square occlusion scaled to a ``width`` × ``height`` image.

    200 px at 1080 × 720, scaled by the square root of the area ratio so that the square covers
    the same share of the image; never larger than the image's shorter side, never below 1 px.
    """
    pw, ph = PAPER_SIZE
    s = round(side_at_1080x720 * math.sqrt((width * height) / (pw * ph)))
    return int(max(1, min(s, width, height)))


def _to_uint8(x: np.ndarray) -> np.ndarray:
    # Round to nearest then saturate, as OpenCV's convertTo (the publisher's cv.imwrite) does.
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def _gaussian(img: np.ndarray, rng: np.random.Generator, var: float) -> np.ndarray:
    noise = rng.normal(0.0, math.sqrt(var), img.shape) * 255.0
    return _to_uint8(img.astype(np.float64) + noise)


def _speckle(img: np.ndarray, rng: np.random.Generator, var: float) -> np.ndarray:
    x = img.astype(np.float64)
    noise = rng.normal(0.0, math.sqrt(var), img.shape)
    return _to_uint8(x + x * noise)


def _impulse(img: np.ndarray, rng: np.random.Generator, p: float) -> np.ndarray:
    out = img.copy()
    u = rng.random(img.shape[:2])
    out[u < p / 2] = 0
    out[u > 1 - p / 2] = 255
    return out


def _gamma(img: np.ndarray, rng: np.random.Generator, gamma: float) -> np.ndarray:
    table = gamma_table(gamma)
    return table[img]


def gamma_table(gamma: float) -> np.ndarray:
    """The publisher's 256-entry lookup table: ``floor(255 · (i / 255) ** (1 / gamma))``, uint8."""
    if not gamma > 0:
        raise PerturbationError(f"gamma must be > 0, not {gamma}")
    i = np.arange(256, dtype=np.float64)
    return (((i / 255.0) ** (1.0 / gamma)) * 255.0).astype(np.uint8)


def _occlusion(img: np.ndarray, rng: np.random.Generator, side_at_1080x720: float) -> np.ndarray:
    h, w = img.shape[:2]
    s = occlusion_side(w, h, side_at_1080x720)
    # randint(0, W - s) as the publisher's code: high exclusive; a square as wide as the image sits at 0.
    x0 = int(rng.integers(0, w - s)) if w > s else 0
    y0 = int(rng.integers(0, h - s)) if h > s else 0
    color = rng.integers(0, 256, 3).astype(np.uint8)
    out = img.copy()
    out[y0:y0 + s, x0:x0 + s, :] = color
    return out


_FUNCS: dict[str, Callable[..., np.ndarray]] = {
    "gaussian": _gaussian,
    "speckle": _speckle,
    "impulse": _impulse,
    "gamma_0.2": _gamma,
    "gamma_2": _gamma,
    "occlusion": _occlusion,
}

#: the perturbations that draw from their generator (a gamma change is one lookup table: the same every time)
RANDOM = frozenset(name for name, f in _FUNCS.items() if f is not _gamma)


def parse_names(spec: str | list[str] | tuple[str, ...] | None) -> list[str]:
    """``"all"`` → every perturbation; ``"gaussian,impulse"`` or a list → those, checked; None → []."""
    if spec is None:
        return []
    if isinstance(spec, str):
        spec = [s.strip() for s in spec.split(",") if s.strip()]
    names: list[str] = []
    for s in spec:
        if s == "all":
            names.extend(n for n in PERTURBATIONS if n not in names)
        elif s not in PARAMS:
            raise PerturbationError(f"unknown perturbation {s!r}; known: all, {', '.join(PERTURBATIONS)}")
        elif s not in names:
            names.append(s)
    return names


def perturb(image_bgr_uint8: np.ndarray, name: str, rng: np.random.Generator, **params: float) -> np.ndarray:
    """Apply the paper's perturbation ``name`` to a BGR uint8 image ``[H, W, 3]``; return a new one.

    ``rng`` (a ``numpy.random.Generator``) is the only source of randomness: the same generator
    state gives the same image. ``params`` override the paper's values of ``PARAMS[name]`` (for
    example ``var=1e-4`` for Gaussian noise of σ 0.01). Raises :class:`PerturbationError` for an
    unknown name, an unknown parameter, a non-generator ``rng`` or an image that is not BGR uint8.
    """
    if name not in PARAMS:
        raise PerturbationError(f"unknown perturbation {name!r}; known: {', '.join(PERTURBATIONS)}")
    check_image(image_bgr_uint8)
    if not isinstance(rng, np.random.Generator):
        raise PerturbationError(
            f"rng must be a numpy.random.Generator (np.random.default_rng(seed)), not {type(rng).__name__}"
        )
    unknown = set(params) - set(PARAMS[name])
    if unknown:
        raise PerturbationError(
            f"perturbation {name!r} takes {', '.join(PARAMS[name])}, not {', '.join(sorted(unknown))}"
        )
    kw = {**PARAMS[name], **params}
    for k, v in kw.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise PerturbationError(f"perturbation {name!r}: {k} must be a finite number ≥ 0, not {v!r}")
    if name == "impulse" and kw["p"] > 1:
        raise PerturbationError(f"perturbation 'impulse': p is a probability (0…1), not {kw['p']}")
    return _FUNCS[name](image_bgr_uint8, rng, **kw)
