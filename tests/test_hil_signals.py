"""Stop signals and a lost adapter in every command that can move a servo, on the HIL rig.

Each test runs the real command line in a child process on ``--rig hil`` (the emulator lives in
that process, behind the real driver and SDK), waits until a servo's torque is on (the command is
moving it), sends the signal, and reads what the emulated servos recorded themselves
(``I2J_HIL_RECORD``: JSON lines with ``time.monotonic()``, the machine's clock, so the bound is
measured from the signal to the servo's own torque-off, however slow the machine is).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BOUND = 0.5  # s: signal → every servo torque-off (and, for a lost adapter, → exit)


def _records(path: Path) -> list[dict]:
    return [json.loads(l) for l in path.read_text().splitlines()] if path.exists() else []


def _torque(path: Path) -> dict[tuple, list[tuple[float, int]]]:
    out: dict[tuple, list] = {}
    for r in _records(path):
        if "torque" in r:
            out.setdefault((r["port"], r["id"]), []).append((r["t"], r["torque"]))
    return out


def _run(args: list[str], tmp: Path, sig=None, second: bool = False, wait_s: float = 0.3, env_extra=None):
    """Run ``i2j ARGS``; once a servo is on, wait ``wait_s`` and send ``sig`` (twice with ``second``).
    Returns (exit status, stderr, time of the signal, time of exit, record file)."""
    rec = tmp / f"hil-{len(list(tmp.iterdir()))}.jsonl"
    env = dict(os.environ, I2J_HIL_RECORD=str(rec), PYTHONPATH=str(ROOT), **(env_extra or {}))
    p = subprocess.Popen([sys.executable, "-m", "i2j", *args], cwd=tmp, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while p.poll() is None and time.monotonic() - t0 < 120:
        if any(v == 1 for ts in _torque(rec).values() for _, v in ts):
            break
        time.sleep(0.01)
    if sig is not None:
        assert p.poll() is None, f"i2j {' '.join(args)} ended before it moved: {p.communicate()[1][-2000:]}"
    t_sig = None
    if sig is not None:
        time.sleep(wait_s)
        t_sig = time.monotonic()
        p.send_signal(sig)
        if second:
            time.sleep(0.005)
            p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    return p.returncode, err, t_sig, time.monotonic(), rec


def _assert_released(rec: Path, t_sig: float) -> None:
    torque = _torque(rec)
    assert torque, "the emulated servos recorded nothing"
    for servo, ts in torque.items():
        t_last, v_last = ts[-1]
        assert v_last == 0, f"servo {servo} left with torque on: {ts}"
        if any(v == 1 and t < t_sig for t, v in ts):
            assert t_last - t_sig <= BOUND, f"servo {servo}: torque off {t_last - t_sig:.3f} s after the signal"


def _assert_one_line(err: str, what: str) -> None:
    assert "Traceback" not in err, err
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1 and what in lines[0], lines


def test_servo_sigterm_with_recording_and_a_second_signal(tmp_path):
    from rig.telemetry import read_recording

    rc, err, t_sig, _, rec = _run(["servo", "--rig", "hil", "--model", "sim", "--target", "b=-5.0", "--record",
                                   "run.rrd"], tmp_path, signal.SIGTERM, second=True)
    assert rc == 143
    _assert_one_line(err, "stopped by SIGTERM")
    _assert_released(rec, t_sig)
    assert not read_recording(tmp_path / "run.rrd").truncated  # closed with its footer


def test_servo_sigint_without_recording(tmp_path):
    rc, err, t_sig, _, rec = _run(["servo", "--rig", "hil", "--model", "sim", "--target", "b=-5.0"], tmp_path,
                                  signal.SIGINT)
    assert rc == 130
    _assert_one_line(err, "stopped by SIGINT")
    _assert_released(rec, t_sig)


def test_demo_sighup_with_recording(tmp_path):
    from rig.telemetry import read_recording

    rc, err, t_sig, _, rec = _run(["demo", "--rig", "hil", "--record", "demo.rrd"], tmp_path, signal.SIGHUP,
                                  wait_s=1.0)
    assert rc == 129
    _assert_one_line(err, "stopped by SIGHUP")
    _assert_released(rec, t_sig)
    assert not read_recording(tmp_path / "demo.rrd").truncated


def test_calibrate_sighup(tmp_path):
    rc, err, t_sig, _, rec = _run(["calibrate", "--rig", "hil", "--model", "sim", "--out", "c.toml", "--json"],
                                  tmp_path, signal.SIGHUP, wait_s=0.5)
    assert rc == 129
    _assert_one_line(err, "stopped by SIGHUP")
    _assert_released(rec, t_sig)


def test_dataset_acquire_sigterm(tmp_path):
    rc, err, t_sig, _, rec = _run(["dataset", "acquire", "--rig", "hil", "--out", "ds", "--n", "50", "--json"],
                                  tmp_path, signal.SIGTERM, wait_s=1.5)
    assert rc == 143
    _assert_one_line(err, "stopped by SIGTERM")
    _assert_released(rec, t_sig)
    from rig.dataset import Dataset

    assert len(Dataset(tmp_path / "ds", check_images=False)) >= 1  # what was stored stays


def test_rig_move_sigint(tmp_path):
    rc, err, t_sig, _, rec = _run(["rig", "move", "--rig", "hil", "--joint", "b", "--q", "-5.0"], tmp_path,
                                  signal.SIGINT, wait_s=0.1)
    assert rc == 130
    _assert_one_line(err, "stopped by SIGINT")
    _assert_released(rec, t_sig)


def test_bench_loop_sigterm(tmp_path):
    rc, err, t_sig, _, rec = _run(["bench", "loop", "--rig", "hil", "--quick"], tmp_path, signal.SIGTERM, wait_s=1.0)
    assert rc == 143
    _assert_one_line(err, "stopped by SIGTERM")
    _assert_released(rec, t_sig)


def test_a_rig_may_ask_to_hold_on_stop(tmp_path):
    (tmp_path / "hold.toml").write_text(
        '[rig]\non_stop = "hold"\n[camera]\nsource = "sim"\nwidth = 480\nheight = 330\n'
        '[[joint]]\nname = "b"\nservo = "emulated"\nmodel = "xm430"\nid = 2\nmin = -5.24\nmax = 5.24\n')
    rc, err, t_sig, _, rec = _run(["rig", "move", "--rig", "hold.toml", "--joint", "b", "--q", "-5.0"], tmp_path,
                                  signal.SIGTERM, wait_s=0.1)
    assert rc == 143
    _assert_one_line(err, "stopped by SIGTERM")
    (ts,) = _torque(rec).values()
    assert ts[-1][1] == 1  # still holding when the process left


def test_unplugged_adapter_exits_1_within_half_a_second_with_one_line(tmp_path):
    from rig.telemetry import read_recording

    # the demo: a run of moves, so the adapter goes while the loop is talking to the servos
    rc, err, _, t_exit, rec = _run(["demo", "--rig", "hil", "--record", "run.rrd", "--inject", "unplug@3.5"], tmp_path)
    onset = next(r["t"] for r in _records(rec) if r.get("fault") == "unplug")
    assert rc == 1
    _assert_one_line(err, "the serial adapter on")
    assert "termios" not in err.split("is gone")[0] and "is gone" in err
    assert t_exit - onset <= BOUND, t_exit - onset
    assert not read_recording(tmp_path / "run.rrd").truncated


def test_inject_is_refused_off_a_hil_rig(tmp_path):
    p = subprocess.run([sys.executable, "-m", "i2j", "rig", "move", "--rig", "sim", "--joint", "b", "--q", "1",
                        "--inject", "unplug@1"], cwd=tmp_path, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    _assert_one_line(p.stderr, "--inject needs a hardware-in-the-loop rig")
