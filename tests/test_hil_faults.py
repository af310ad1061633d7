"""Faults on the hardware-in-the-loop rig, through the real DynamixelServo and dynamixel-sdk.

Each test opens ``--rig hil`` (simulated joints behind the Dynamixel emulator on pseudo-terminals,
the wall clock) with a fault plan (``rig.faults``, the same as ``--inject``), drives the shipped
``sim`` model's loop into the fault and asserts the outcome and its time bound. Bounds are measured
from the fault's onset (the schedule's own record) to what the emulated servos record themselves
(``torque_log``, ``write_times``: ``time.monotonic()``), so a loaded machine slows the run, not the
measurement. On a machine so loaded that the loop's compute overruns its frame period for 15 frames
in a row, the overrun watchdog would hold the servos first; the tests of the other faults count
overruns without that stop (``overrun_streak=None``), the overrun test keeps it.
"""

from __future__ import annotations

import math
import time

import pytest

from controller.servo_loop import build_loop, loop_threads
from rig.assembly import open_rig
from rig.errors import PortLostError, ServoError
from rig.faults import FaultPlan, parse_fault
from rig.load import load_rig

# Documented bounds (docs/reliability.md)
SILENT_BOUND = 0.25    # s: silent servo onset → torque off on every other servo (3 tries × 34 ms + a cycle)
ERROR_BOUND = 0.10     # s: error bits onset → torque off on every servo (one cycle + one transaction each)
WATCHDOG = 0.30        # s: the loop's stale bound
CHECKSUM_TRIES = 3     # tries of one transaction (DynamixelBus.retries): a garbled reply is retried
ONSET = 2.0            # s after the rig opens: the loop is running by then (sensor warmed up)


@pytest.fixture(scope="module")
def sensor():
    from i2j.sensor import JointSensor

    loop_threads(1)
    s = JointSensor.load("sim")
    with open_rig(load_rig("hil")) as rig:  # the rig's gain designs cached (a cold one takes seconds), so
        build_loop(rig, s)  # each test's loop is running before its fault's onset, ONSET after the rig opens
    return s


def _servo(rig, joint):
    emu, id = rig.emulated.ids[joint]
    return emu.servos[id]


def _drive(rig, loop, after: float, targets=({"b": -3.5}, {"b": 3.5}), cap: float = 30.0):
    """Run the loop over alternating targets until it stops, or until every planned fault has acted
    and ``after`` s have passed since the last onset (at most ``cap`` s): on a loaded machine the
    loop may be slow to start, so the window is counted from the onsets, not from the rig's opening."""
    res = None
    k = 0
    last = max(f.at for f in rig.faults.faults)
    loop.start()
    assert rig.faults.now() < min(f.at for f in rig.faults.faults), "the loop started after the fault's onset"
    while rig.faults.now() < min(cap, last + after) or (rig.faults.now() < cap and not _all_acted(rig)):
        res = loop.run(targets[k % len(targets)], timeout=2.0)
        k += 1
        if res.stopped:
            break
    return res


def _all_acted(rig) -> bool:
    from rig.faults import BUS_KINDS

    return len(rig.faults.fired) >= sum(f.kind in BUS_KINDS for f in rig.faults.faults)


def _open(*faults):
    return open_rig(load_rig("hil"), faults=FaultPlan.parse(list(faults)))


def _onset(rig, kind):
    return next(t for t, f in rig.faults.fired if f.kind == kind)


def test_fault_texts_parse_and_bad_ones_are_refused():
    f = parse_fault("silent@1.5:b,4")
    assert (f.kind, f.at, f.joint, f.count) == ("silent", 1.5, "b", 4)
    assert parse_fault("error_bits@2:a").bits == 32
    assert parse_fault("stall@1:0.5").window() == (1.0, 1.5)
    assert math.isinf(parse_fault("nan@3").duration)
    from rig.errors import FaultError

    for bad in ("silent@1", "nope@1", "stall@x:1", "unplug@1:b", "error_bits@1:a,999", "slow@1"):
        with pytest.raises(FaultError):
            parse_fault(bad)
    with pytest.raises(FaultError, match="hardware-in-the-loop"):
        open_rig(load_rig("sim"), faults=FaultPlan.parse(["unplug@1"]))


def test_inject_off_a_hil_rig_is_refused_by_open_rig_check_on_the_command_line(capsys):
    """One check (``FaultPlan.check_rig``): ``open_rig`` refuses a plan on a simulated rig, and the
    command line refuses it with the same message, as one line, exit 2, before anything runs
    (``bench filter`` opens no rig, so it would otherwise ignore the plan)."""
    from i2j.cli import main
    from rig.errors import FaultError

    with pytest.raises(FaultError) as refused:
        open_rig(load_rig("sim"), faults=FaultPlan.parse(["unplug@1"]))
    assert str(refused.value).startswith("--inject needs a hardware-in-the-loop rig") and "sim has none" in str(refused.value)
    for argv in (["rig", "move", "--rig", "sim", "--joint", "b", "--q", "1"], ["bench", "filter"]):
        code = main(argv + ["--inject", "unplug@1"])
        err = capsys.readouterr().err
        assert code == 2 and err == f"i2j {' '.join(argv[:2])}: error: {refused.value}\n", err


def test_silent_servo_retries_then_every_joint_stops_safely(sensor):
    rig = _open(f"silent@{ONSET}:b")
    try:
        loop = build_loop(rig, sensor, overrun_streak=None)
        res = _drive(rig, loop, 2.0)
        onset = _onset(rig, "silent")
        assert res.stopped == "servo" and "does not answer after 3 tries" in res.stop_text
        a_off = [t for t, v, _ in _servo(rig, "a").torque_log if v == 0 and t >= onset]
        assert a_off and a_off[0] - onset <= SILENT_BOUND, (a_off, onset)
        # no stale encoder value: the silent servo's position cannot be read, it is not remembered
        with pytest.raises(ServoError, match="does not answer"):
            rig.servos["b"].read()
    finally:
        # closing says that b could not be reached to turn its torque off (it is silent for good)
        with pytest.raises(ServoError, match="id 2 .*does not answer"):
            rig.close()
    assert _servo(rig, "a").get("torque_enable") == 0


def test_a_few_lost_replies_are_absorbed_by_the_retries(sensor):
    with _open(f"silent@{ONSET}:b,2") as rig:
        loop = build_loop(rig, sensor, overrun_streak=None)
        res = _drive(rig, loop, 1.0)
        assert rig.faults.fired and res is not None and not res.stopped


def test_a_short_burst_of_bad_checksums_is_retried_and_the_loop_goes_on(sensor):
    # 2 garbled status packets, below the 3 tries of a transaction: the third try reads a good one
    with _open(f"checksum@{ONSET}:b,{CHECKSUM_TRIES - 1}") as rig:
        loop = build_loop(rig, sensor, overrun_streak=None)
        res = _drive(rig, loop, 1.0)
        onset = _onset(rig, "checksum")
        emu, id = rig.emulated.ids["b"]
        assert not emu._faults.get(id), "the burst was not used up: the garbled replies were never sent"
        assert res is not None and not res.stopped
        assert [h for h in res.history if rig.clock.origin + h.t > onset + 0.5], "the loop did not go on"
        assert all(v == 1 for t, v, _ in _servo(rig, "b").torque_log if t >= onset)  # torque stayed on


@pytest.mark.parametrize("joint", ["a", "b"])  # a: AX-12A, Protocol 1.0 checksum; b: XM430, Protocol 2.0 CRC
def test_a_long_burst_of_bad_checksums_stops_every_joint_safely_as_a_silent_servo(sensor, joint):
    # as many garbled packets as a transaction has tries (the documented default burst): ServoCorruptError
    with _open(f"checksum@{ONSET}:{joint}") as rig:
        assert rig.faults.faults[0].count == CHECKSUM_TRIES
        loop = build_loop(rig, sensor, overrun_streak=None)
        res = _drive(rig, loop, 2.0)
        onset = _onset(rig, "checksum")
        assert res.stopped == "servo" and "garbled status packets after 3 tries" in res.stop_text, res.stop_text
        for n in ("a", "b"):  # the burst is spent: the garbled servo's torque-off is acknowledged too
            off = [t for t, v, _ in _servo(rig, n).torque_log if v == 0 and t >= onset]
            assert off and off[0] - onset <= SILENT_BOUND, (n, off, onset)
    assert all(_servo(rig, n).get("torque_enable") == 0 for n in ("a", "b"))


def test_error_bits_are_named_not_retried_and_stop_every_servo(sensor):
    with _open(f"error_bits@{ONSET}:a") as rig:
        loop = build_loop(rig, sensor, overrun_streak=None)
        res = _drive(rig, loop, 2.0)
        onset = _onset(rig, "error_bits")
        a, b = _servo(rig, "a"), _servo(rig, "b")
        assert res.stopped == "servo"
        assert "error bits 0x20 (overload)" in res.stop_text
        # the servo cut its own torque (alarm shutdown), the driver turned the other one off
        assert [c for t, v, c in a.torque_log if v == 0 and t >= onset][0].startswith("alarm shutdown")
        b_off = [t for t, v, _ in b.torque_log if v == 0 and t >= onset]
        assert b_off and b_off[0] - onset <= ERROR_BOUND
        # no blind retry: a's goal after the onset was sent once, and torque never came back on
        goals_after = [n for (n, _), t in zip(a.writes, a.write_times) if n == "goal_position" and t >= onset]
        assert len(goals_after) <= 1
        assert all(v == 0 for t, v, _ in a.torque_log if t >= onset)
        assert a.get("torque_enable") == 0  # no automatic reboot either: it is still in alarm


def test_port_lost_is_a_named_error_and_the_sdk_state_is_reset(sensor):
    with _open(f"unplug@{ONSET}") as rig:
        loop = build_loop(rig, sensor, overrun_streak=None)
        t_err = None
        with pytest.raises(PortLostError, match="the serial adapter on .* is gone"):
            try:
                _drive(rig, loop, 2.0)
            finally:
                t_err = time.monotonic()
        onset = _onset(rig, "unplug")
        assert t_err - onset <= 0.5
        assert loop.stopped == "port"
        bus = rig.servos["a"].bus
        assert not bus.is_open and not bus._ph.is_using


@pytest.mark.parametrize("fault", ["stall", "frozen"])
def test_camera_stall_or_frozen_frames_hold_within_the_watchdog_bound(sensor, fault):
    with _open(f"{fault}@{ONSET}:3.0") as rig:
        loop = build_loop(rig, sensor, overrun_streak=None)
        res = _drive(rig, loop, 2.5)
        onset = rig.faults.origin + ONSET
        assert res.stopped == "stale"
        stop = next(e for e in loop.events if e["text"].startswith("watchdog"))
        held_at = rig.clock.origin + stop["t"]
        # the camera's own read timeout (2 s for a real one) does not matter: the loop waits no longer
        assert 0 < held_at - onset <= WATCHDOG + 0.05, held_at - onset
        counts = loop.faults()
        assert counts["frozen_frames" if fault == "frozen" else "frame_timeouts"] > 0


def test_compute_overruns_are_counted_and_stop_after_fifteen_in_a_row(sensor, tmp_path):
    from controller.servo_loop import OVERRUN_STREAK
    from rig.telemetry import Recorder, read_recording

    path = tmp_path / "run.rrd"
    with _open(f"slow@{ONSET}:0.05") as rig, Recorder(path, joints=rig.joints) as rec:
        loop = build_loop(rig, sensor, recorder=rec)
        res = _drive(rig, loop, 3.0)
        assert res.stopped == "overrun"
        assert loop.faults()["overruns"] >= OVERRUN_STREAK == 15
    r = read_recording(path)
    texts = [str(x) for x in r["events"].values]
    assert sum("compute overrun" in t for t in texts) >= OVERRUN_STREAK


def test_nan_readings_are_missing_and_a_nan_command_never_reaches_the_port(sensor):
    with _open(f"nan@{ONSET}") as rig:
        loop = build_loop(rig, sensor, overrun_streak=None)
        res = _drive(rig, loop, 2.0)
        assert res.stopped == "stale" and loop.faults()["nan_readings"] > 0
        b = _servo(rig, "b")
        n = len(b.writes)
        with pytest.raises(ServoError, match="not a number"):
            rig.servos["b"].command(math.nan)
        assert len(b.writes) == n  # nothing was sent


@pytest.mark.parametrize("which", ["FaultySensor", "FaultyCamera"])
def test_the_fault_wrappers_copy_and_a_half_built_one_has_no_recursion(which):
    """An attribute looked up before ``__init__`` set the wrapped object (copy, unpickling) is an
    ``AttributeError``, not a ``RecursionError``; a copy forwards to the same wrapped object."""
    import copy
    from types import SimpleNamespace

    from controller.sensor_faults import FaultySensor
    from rig.faults import FaultyCamera

    inner = SimpleNamespace(joints=["a"], fps=30.0, read=lambda: None)
    cls = {"FaultySensor": FaultySensor, "FaultyCamera": FaultyCamera}[which]
    half = cls.__new__(cls)
    with pytest.raises(AttributeError):
        half.fps
    whole = cls(inner, FaultPlan.parse(["nan@1"] if which == "FaultySensor" else ["stall@1:1"]).start(None))
    twin = copy.copy(whole)
    assert twin.fps == 30.0 and (twin.sensor if which == "FaultySensor" else twin.camera) is inner
