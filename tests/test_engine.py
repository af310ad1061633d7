"""The sensor's engines: ONNX Runtime equal to torch, the exported form's cache, a cached load
without torch, and the fallback to torch where ONNX Runtime is absent."""

import json
import logging
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from conftest import ROOT, make_image
from i2j.errors import CheckpointError, SensorError
from i2j.sensor import JointSensor, exported
from i2j.sensor.checkpoint import save_checkpoint
from i2j.sensor.engine import exporter_available, onnx_available
from i2j.sensor.models import build_model
from i2j.sensor.preprocess import Preprocess

needs_onnx = pytest.mark.skipif(not (onnx_available() and exporter_available()),
                                reason="the ONNX engine needs onnxruntime and onnx (pip install -e \".[fast]\"), "
                                       "not installed here: the torch engine serves")
PRE = Preprocess(64, 48, "area", (0.1, 0.0, 1.0, 0.9), "bgr")
TOL = 1e-5  # rad: the ONNX engine's readings against torch's, values and σ


def _ckpt(path, seed=0, scale_b=0.5):
    torch.manual_seed(seed)
    m = build_model("fast", 2, PRE)
    d = {"arch": "fast", "preprocess": PRE.to_dict(), "joints": ["a", "b"], "state_dict": m.state_dict(),
         "calibration": {"a": {"sigma_scale": 2.0}, "b": {"sigma_scale": scale_b}}}
    return save_checkpoint(path, d)


def _frames(n=6, w=480, h=330):
    return [make_image(k, w, h) for k in range(n)]


def _same(a: JointSensor, b: JointSensor, frames) -> float:
    (v1, s1), (v2, s2) = a.predict(frames), b.predict(frames)
    assert v1.shape == v2.shape == (len(frames), len(a.joints))
    return max(float(np.abs(v1 - v2).max()), float(np.abs(s1 - s2).max()))


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A fresh cache folder for the exported forms (``$I2J_CACHE_DIR``)."""
    d = tmp_path / "cache"
    monkeypatch.setenv(exported.CACHE_ENV, str(d))
    return d


def test_preprocess_array_is_the_training_tensor_to_the_bit():
    pre = Preprocess(64, 48, "area", None, "rgb", mean=(0.4, 0.5, 0.6), std=(0.2, 0.25, 0.3))
    b = pre.batch_uint8(_frames(3))
    x = pre.array(b)
    assert x.dtype == np.float32 and x.shape == (3, 3, 48, 64) and x.flags["C_CONTIGUOUS"]
    assert np.array_equal(x, pre.tensor(b).numpy())


def test_an_unknown_engine_is_refused(tmp_path):
    p = _ckpt(tmp_path / "m.pt")
    with pytest.raises(SensorError, match="engine 'tensorrt': use one of auto, onnx, torch"):
        JointSensor.load(p, engine="tensorrt")


@needs_onnx
def test_onnx_reads_as_torch_on_a_small_model(tmp_path, cache):
    p = _ckpt(tmp_path / "m.pt")
    on, to = JointSensor.load(p, engine="onnx"), JointSensor.load(p, engine="torch")
    assert (on.engine, to.engine) == ("onnx", "torch") and on.model is None and to.model is not None
    assert JointSensor.load(p).engine == "onnx"  # auto, where ONNX Runtime is installed
    assert _same(on, to, _frames() + _frames(2, 1080, 720)) <= TOL
    assert _same(on, to, _frames(1)) <= TOL  # batch 1 as the loop runs it: the batch axis is free
    on.set_threads(2)
    assert on.threads == 2 and _same(on, to, _frames(3)) <= TOL


@needs_onnx
@pytest.mark.slow
@pytest.mark.parametrize("name", ["sim", "ccr-real"])
def test_onnx_reads_as_torch_on_the_shipped_models(name, cache):
    from rig.sim.render import render

    on, to = JointSensor.load(name, engine="onnx"), JointSensor.load(name, engine="torch")
    rng = np.random.default_rng(1)
    # the simulated arm over the joints' range (b through its slack zones), and noise
    sim_frames = [render({"a": float(a), "b": float(b)}, 480, 330, rng=rng)
                  for a, b in zip(np.linspace(9.4, 11.2, 8), np.linspace(-5.2, 5.2, 8))]
    noise = [rng.integers(0, 256, (330, 480, 3), np.uint8) for _ in range(4)]
    assert _same(on, to, sim_frames + noise) <= TOL
    assert on.blind_sigma == to.blind_sigma and on.blind_zones == to.blind_zones and on.joints == to.joints


@needs_onnx
def test_the_cache_is_made_once_and_reused(tmp_path, cache, monkeypatch):
    p = _ckpt(tmp_path / "m.pt")
    s1 = JointSensor.load(p, engine="onnx")
    made = sorted(cache.iterdir())
    assert [f.suffix for f in made] == [".json", ".onnx"]
    meta = json.loads(made[0].read_text())
    assert meta["checkpoint_sha256"] == exported.sha256(p) and meta["opset"] == 17
    assert meta["checkpoint"]["joints"] == ["a", "b"] and "state_dict" not in meta["checkpoint"]
    stamps = [f.stat().st_mtime_ns for f in made]

    def no_export(*a, **k):
        raise AssertionError("exported again although the cache holds this checkpoint")

    monkeypatch.setattr(exported, "export", no_export)
    s2 = JointSensor.load(p, engine="onnx")
    assert [f.stat().st_mtime_ns for f in sorted(cache.iterdir())] == stamps
    assert _same(s1, s2, _frames(2)) == 0.0


@needs_onnx
def test_a_changed_checkpoint_is_exported_again(tmp_path, cache):
    p = tmp_path / "m.pt"
    _ckpt(p, seed=0)
    old = JointSensor.load(p, engine="onnx")
    first = {f.name for f in cache.iterdir()}
    _ckpt(p, seed=1, scale_b=0.7)  # other weights and calibration, same file name
    new = JointSensor.load(p, engine="onnx")
    now = {f.name for f in cache.iterdir()}
    assert len(now) == 2 and not (now & first)  # the old entry is gone with the old hash
    assert new.sigma_scale[1] == 0.7 and _same(old, new, _frames(2)) > 1e-3
    assert _same(new, JointSensor.load(p, engine="torch"), _frames(2)) <= TOL


@needs_onnx
@pytest.mark.parametrize("damage", ["onnx bytes", "sidecar json", "sidecar of another checkpoint"])
def test_a_damaged_cache_entry_is_refused_and_made_again(tmp_path, cache, caplog, damage):
    p = _ckpt(tmp_path / "m.pt")
    JointSensor.load(p, engine="onnx")
    side = next(cache.glob("*.json"))
    if damage == "onnx bytes":
        b = bytearray(side.with_suffix(".onnx").read_bytes())
        b[len(b) // 2] ^= 0xFF  # one flipped byte in the weights: ONNX Runtime would run it
        side.with_suffix(".onnx").write_bytes(bytes(b))
    elif damage == "sidecar json":
        side.write_text(side.read_text()[:100])
    else:
        meta = json.loads(side.read_text())
        side.write_text(json.dumps(dict(meta, checkpoint_sha256="0" * 64)))
    with pytest.raises(exported.CacheDamaged):
        exported.find(p, exported.sha256(p))
    with caplog.at_level(logging.WARNING, logger="i2j.sensor.joint_sensor"):
        s = JointSensor.load(p, engine="onnx")
    assert "refused, made again from the checkpoint" in caplog.text
    assert s.engine == "onnx" and _same(s, JointSensor.load(p, engine="torch"), _frames(2)) <= TOL
    assert exported.find(p, exported.sha256(p)) is not None  # whole again


@needs_onnx
def test_beside_the_checkpoint_else_the_user_cache(tmp_path, monkeypatch):
    monkeypatch.delenv(exported.CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    (tmp_path / "w").mkdir()
    p = _ckpt(tmp_path / "w" / "m.pt")
    JointSensor.load(p, engine="onnx")
    assert len(list((tmp_path / "w" / exported.BESIDE).glob("m-*.onnx"))) == 1
    # where beside it cannot be written (here: a file in the way; an installed package's folder)
    (tmp_path / "ro").mkdir()
    q = _ckpt(tmp_path / "ro" / "m.pt")
    (tmp_path / "ro" / exported.BESIDE).write_text("not a folder")
    s = JointSensor.load(q, engine="onnx")
    assert s.engine == "onnx" and len(list((tmp_path / "xdg" / "i2j").glob("m-*.onnx"))) == 1


def test_every_test_caches_in_a_temporary_folder_not_the_users(isolated_cache):
    from i2j.cache_dir import cache_dirs, user_cache_dir
    from i2j.sensor.joint_sensor import WEIGHTS_DIR

    assert cache_dirs() == exported.cache_dirs(WEIGHTS_DIR / "sim.pt") == [isolated_cache]
    assert user_cache_dir() != isolated_cache and user_cache_dir() not in isolated_cache.parents
    r = _run("from i2j.cache_dir import cache_dirs; print(cache_dirs())", {})  # a subprocess inherits it
    assert r.returncode == 0 and r.stdout.strip() == str([isolated_cache]), r.stderr


def _run(code: str, env_extra: dict) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), **env_extra)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, cwd=ROOT,
                          env=env, timeout=300)


@needs_onnx
def test_a_cached_load_imports_no_torch(tmp_path, cache):
    p = _ckpt(tmp_path / "m.pt")
    ref = JointSensor.load(p, engine="torch").predict(_frames(2))
    JointSensor.load(p, engine="onnx")  # makes the entry
    r = _run(f"""
        import sys, json
        import numpy as np
        from i2j.sensor import JointSensor
        sys.path.insert(0, {str(ROOT / 'tests')!r})
        from conftest import make_image
        s = JointSensor.load({str(p)!r})
        v, sg = s.predict([make_image(k, 480, 330) for k in range(2)])
        print(json.dumps({{"engine": s.engine, "torch": "torch" in sys.modules, "v": v.tolist(), "s": sg.tolist()}}))
    """, {exported.CACHE_ENV: str(cache)})
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["engine"] == "onnx" and out["torch"] is False
    assert np.abs(np.array(out["v"]) - ref[0]).max() <= TOL and np.abs(np.array(out["s"]) - ref[1]).max() <= TOL


def test_without_onnxruntime_torch_serves(tmp_path, cache):
    p = _ckpt(tmp_path / "m.pt")
    r = _run(f"""
        import sys
        sys.modules["onnxruntime"] = None  # as where it is not installed
        from i2j.sensor import JointSensor
        from i2j.errors import SensorError
        s = JointSensor.load({str(p)!r})
        print(s.engine, s.threads)
        try:
            JointSensor.load({str(p)!r}, engine="onnx")
        except SensorError as e:
            print("refused:", e)
    """, {exported.CACHE_ENV: str(cache)})
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert lines[0].split()[0] == "torch"
    assert lines[1].startswith("refused: engine 'onnx' needs onnxruntime") and 'pip install -e ".[fast]"' in lines[1]
    assert not cache.exists() or not any(cache.iterdir())  # nothing exported for an engine that cannot run it


def test_without_onnx_to_export_torch_serves(tmp_path, cache):
    if not onnx_available():
        pytest.skip("onnxruntime is not installed here: the test without onnxruntime covers this")
    p = _ckpt(tmp_path / "m.pt")
    r = _run(f"""
        import sys
        sys.modules["onnx"] = None  # onnxruntime installed, the exporter's onnx package not
        from i2j.sensor import JointSensor
        from i2j.errors import SensorError
        print(JointSensor.load({str(p)!r}).engine)
        try:
            JointSensor.load({str(p)!r}, engine="onnx")
        except SensorError as e:
            print("refused:", e)
    """, {exported.CACHE_ENV: str(cache)})
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert lines[0] == "torch" and "making one needs the onnx package" in lines[1]


def test_free_core_sees_another_process_busy_but_not_its_own_threads():
    """A busy process beside this one takes the spare core; this process's own spinning threads do not."""
    import subprocess
    import sys
    import threading

    from i2j.sensor.engine import free_core, others_running, usable_cores

    if not os.path.exists("/proc/loadavg") or usable_cores() != 2:
        pytest.skip("needs Linux /proc and exactly 2 usable cores (the check's arithmetic is per core)")
    if others_running() != 0:
        pytest.skip("another process is running now: the quiet case cannot be checked")
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            pass

    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()
    try:
        assert others_running(samples=9) == 0  # our own runnable thread is not another's load
    finally:
        stop.set()
        spinner.join()
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        import time
        time.sleep(0.3)
        assert others_running(samples=9) >= 1 and not free_core()
    finally:
        hog.kill()
        hog.wait()
