"""controller.design_cache: a gain design read back at a warm start equals the fresh one, and a warm
start imports no python-control; the law's closed-form discrete parts equal python-control's."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller import design_cache
from controller.design import DesignError, design_pid, pid_discrete_parts
from controller.plant import ServoPlant

ROOT = Path(__file__).resolve().parents[1]
DT = 1 / 30


@pytest.fixture
def cache(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("I2J_CACHE_DIR", str(d))
    return d


def _same(a, b):
    assert a.summary() == b.summary()
    assert np.array_equal(a.closed_loop_poles, b.closed_loop_poles)
    assert (a.joint, a.servo, a.extra_delay) == (b.joint, b.servo, b.extra_delay)


@pytest.mark.parametrize("plant, delay, gains", [
    (ServoPlant("a"), 0.05, {}),
    (ServoPlant("b", tau=0.08, dead_time=0.02, gain=0.9, max_speed=3.0), 0.0733, {}),
    (ServoPlant("a"), 0.05, {"kp": 0.2, "ki": 3.0}),
    (ServoPlant("a"), 0.05, {"kp": 0.2, "ki": 2.0, "kd": 0.002, "tf": 0.02}),
])
def test_a_design_read_back_equals_the_fresh_one(cache, plant, delay, gains):
    cold = design_cache.cached_design_pid(plant, DT, delay, **gains)
    entries = list(cache.glob("design-*.json"))
    assert len(entries) == 1
    warm = design_cache.cached_design_pid(plant, DT, delay, **gains)
    fresh = design_pid(plant, DT, delay, **gains)
    _same(warm, fresh)
    _same(cold, fresh)
    assert warm is not cold
    # the transfer functions a read-back design makes on demand are python-control's own
    assert warm.loop.dt == pytest.approx(DT)
    assert np.allclose(warm.loop.num[0][0], fresh.loop.num[0][0], rtol=0, atol=1e-12)
    assert np.allclose(warm.loop.den[0][0], fresh.loop.den[0][0], rtol=0, atol=1e-12)


def test_every_input_of_the_design_is_in_its_key(cache):
    p = ServoPlant("a")
    base = design_cache.cached_design_pid(p, DT, 0.05)
    others = [design_cache.cached_design_pid(ServoPlant("a", tau=0.06), DT, 0.05),
              design_cache.cached_design_pid(p, DT, 0.06),
              design_cache.cached_design_pid(p, 1 / 25, 0.05),
              design_cache.cached_design_pid(p, DT, 0.05, pm_target=55.0),
              design_cache.cached_design_pid(p, DT, 0.05, kp=0.3)]
    assert len(list(cache.glob("design-*.json"))) == 6
    assert all(o.ki != base.ki for o in others)
    keys = {design_cache.key_of(design_cache.inputs_of(p, DT, 0.05, {}))}
    keys.add(design_cache.key_of(design_cache.inputs_of(p, DT, 0.05, {"pm_min": 45.0})))  # the default, spelt out
    assert len(keys) == 1


def test_an_entry_from_other_design_code_is_not_used(cache, monkeypatch):
    p = ServoPlant("a")
    design_cache.cached_design_pid(p, DT, 0.05)
    monkeypatch.setattr(design_cache, "code_version", lambda: "another version")
    design_cache.cached_design_pid(p, DT, 0.05)
    assert len(list(cache.glob("design-*.json"))) == 2


def test_a_damaged_or_foreign_entry_is_made_again(cache):
    p = ServoPlant("a")
    fresh = design_cache.cached_design_pid(p, DT, 0.05)
    (entry,) = cache.glob("design-*.json")
    for damage in ("not json{", json.dumps({"format": "i2j-design"}),
                   entry.read_text().replace(repr(fresh.ki), repr(fresh.ki * 2)).replace('"tau": 0.05', '"tau": 0.5')):
        entry.write_text(damage)
        _same(design_cache.cached_design_pid(p, DT, 0.05), fresh)
        assert json.loads(entry.read_text())["design"]["ki"] == fresh.ki


def test_a_cache_that_cannot_be_written_leaves_the_design_as_it_is(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("I2J_CACHE_DIR", str(blocker / "cache"))
    _same(design_cache.cached_design_pid(ServoPlant("a"), DT, 0.05), design_pid(ServoPlant("a"), DT, 0.05))


def test_a_refused_design_is_refused_from_the_cache_too_and_not_stored(cache):
    with pytest.raises(DesignError):
        design_cache.cached_design_pid(ServoPlant("a"), DT, 0.05, kp=0.5, ki=20.0)
    assert not list(cache.glob("design-*.json"))
    with pytest.raises(TypeError, match="no setting"):
        design_cache.cached_design_pid(ServoPlant("a"), DT, 0.05, kq=1.0)


@pytest.mark.parametrize("kp, ki, kd, tf, dt", [(0.3, 5.0, 0.02, 0.01, DT), (0.5, 7.7, 0.0, 0.01, DT),
                                                (0.0, 1.0, 0.005, 0.05, 0.01), (0.1, 0.0, 0.3, 0.002, 0.04)])
def test_the_closed_form_discrete_parts_are_python_controls_c2d(kp, ki, kd, tf, dt):
    import control

    s = control.tf("s")
    got = pid_discrete_parts(kp, ki, kd, tf, dt)
    assert got["kp"] == kp
    if ki:
        si = control.ss(control.c2d(control.ss(ki / s), dt, "zoh"))
        want = (si.A[0, 0], si.B[0, 0], si.C[0, 0])
        assert all(math.isclose(g, w, rel_tol=1e-12, abs_tol=1e-12) for g, w in zip(got["i"], want, strict=True))
    else:
        assert got["i"] is None
    if kd:
        sd = control.ss(control.c2d(control.ss(kd * s / (tf * s + 1)), dt, "zoh"))
        want = (sd.A[0, 0], sd.B[0, 0], sd.C[0, 0], sd.D[0, 0])
        assert all(math.isclose(g, w, rel_tol=1e-12, abs_tol=1e-12) for g, w in zip(got["d"], want, strict=True))
    else:
        assert got["d"] is None


START = """
import sys
sys.path.insert(0, "tests")
from controller.servo_loop import build_loop
from replay_helpers import MockSensor
from rig import load_rig, open_rig
cfg = load_rig("sim")
cfg.camera.width, cfg.camera.height = 96, 66
with open_rig(cfg, seed=0) as rig:
    loop = build_loop(rig, MockSensor(rig.truth, noise=0.01))
    print(sorted(m for m in ("control", "scipy", "matplotlib", "filterpy", "torch") if m in sys.modules))
    print(loop.law.designs()["a"]["ki"])
"""


def test_a_warm_start_imports_no_python_control(tmp_path):
    """A loop's first start designs with python-control; the next reads the designs back and imports
    neither python-control nor scipy, matplotlib, filterpy or torch."""
    import os

    env = dict(os.environ, I2J_CACHE_DIR=str(tmp_path / "cache"), PYTHONPATH=str(ROOT))

    def start():
        r = subprocess.run([sys.executable, "-c", START], capture_output=True, text=True, cwd=ROOT, env=env,
                           check=True)
        modules, ki = r.stdout.splitlines()[-2:]
        return modules, float(ki)

    cold, cold_ki = start()
    warm, warm_ki = start()
    assert "'control'" in cold
    assert warm == "[]"
    assert warm_ki == cold_ki


def test_the_cache_keeps_the_newest_entries_and_the_ones_read_back(cache, monkeypatch):
    """Writing an entry beyond ``MAX_ENTRIES`` removes the oldest by modification time; an entry
    read back counts as new; other files of the folder are left alone."""
    import os
    import time

    monkeypatch.setattr(design_cache, "MAX_ENTRIES", 3)
    p = ServoPlant("a")
    names = {}
    for delay in (0.05, 0.06, 0.07):
        design_cache.cached_design_pid(p, DT, delay)
        names[delay] = f"design-{design_cache.key_of(design_cache.inputs_of(p, DT, delay, {}))[:16]}.json"
    now = time.time()
    for age, delay in ((300, 0.05), (200, 0.06), (100, 0.07)):
        os.utime(cache / names[delay], (now - age, now - age))
    other = cache / "model.onnx"
    other.write_bytes(b"x")
    os.utime(other, (now - 900, now - 900))
    design_cache.cached_design_pid(p, DT, 0.05)  # read back: the oldest becomes the newest
    assert len(list(cache.glob("design-*.json"))) == 3  # a read writes nothing, removes nothing
    design_cache.cached_design_pid(p, DT, 0.08)
    left = {q.name for q in cache.glob("design-*.json")}
    new = f"design-{design_cache.key_of(design_cache.inputs_of(p, DT, 0.08, {}))[:16]}.json"
    assert left == {names[0.05], names[0.07], new}
    assert other.exists()
