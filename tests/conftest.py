"""Shared fixtures. Tests that read the real photographs skip, saying why, where they are absent."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

#: ``estimation.JointFilter``'s settings before the loop's tuning became its defaults. The filter
#: tests below worked out their figures with these (a random-walk rate, accel 0.3, a 1.5 s reset,
#: no wide-σ inflation); they pass them explicitly, as ``bench filter`` does (one definition, there).
from controller.bench_filter import BENCH_FILTER_TUNING as UNTUNED  # noqa: E402


def untuned_filter(*args, **kw):
    """``JointFilter(*args, **kw)`` over :data:`UNTUNED`."""
    from estimation import JointFilter

    return JointFilter(*args, **{**UNTUNED, **kw})


@pytest.fixture(scope="session", autouse=True)
def isolated_cache(tmp_path_factory) -> Path:
    """The session's cache (:mod:`i2j.cache_dir`: exported ONNX forms, the controller's gain designs)
    in a temporary folder, through ``$I2J_CACHE_DIR``: never the user's ``~/.cache/i2j`` nor a
    ``.i2j-cache`` beside the shipped weights. Set before any other fixture (module- and
    session-scoped ones included), for the whole session, so the shipped models are exported once,
    not at every test; a test that needs an empty cache or another folder sets its own
    (monkeypatch restores this one after it), and subprocesses inherit the variable."""
    from i2j.cache_dir import CACHE_ENV

    with pytest.MonkeyPatch.context() as mp:
        d = tmp_path_factory.mktemp("i2j-cache")
        mp.setenv(CACHE_ENV, str(d))
        yield d


def real_data_path() -> Path:
    """The publisher's photographs: $I2J_CCR_REAL, else ../shared/data/ccr-real beside the checkout."""
    env = os.environ.get("I2J_CCR_REAL")
    return Path(env) if env else ROOT.parent / "shared" / "data" / "ccr-real"


@pytest.fixture(scope="session")
def ccr_real_src() -> Path:
    p = real_data_path()
    if not (p / "labels.csv").is_file() or not (p / "imgs").is_dir():
        pytest.skip(f"the real photographs are not at {p} (set I2J_CCR_REAL to the publisher's folder)")
    return p


@pytest.fixture(scope="session")
def ccr_real(ccr_real_src, tmp_path_factory) -> Path:
    """The real photographs imported once per test session into a temporary i2j data set."""
    from rig.ccr import import_ccr

    out = tmp_path_factory.mktemp("ccr") / "ccr-real"
    import_ccr(ccr_real_src, out)
    return out


def make_image(seed: int, w: int = 64, h: int = 48) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
