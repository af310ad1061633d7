"""The hardware-in-the-loop rig: emulated joints in rig files, ``--rig hil``, and the commands on it
(the real DynamixelServo and dynamixel-sdk on the emulator's pseudo-terminals, the wall clock)."""

from __future__ import annotations

import pytest

from rig.errors import RigFileError
from rig.load import load_rig
from rig.rigfile import parse_rig

CAM = {"source": "sim", "width": 480, "height": 330}


def test_emulated_joints_take_the_hidden_keys_and_a_rig_may_hold_on_stop():
    cfg = parse_rig({"camera": CAM, "rig": {"on_stop": "hold"},
                     "joint": [{"name": "b", "servo": "emulated", "model": "xm430", "id": 2, "backlash": 0.04}]})
    assert cfg.is_hil and not cfg.is_sim and cfg.on_stop == "hold" and cfg.joints[0].sim == {"backlash": 0.04}
    assert parse_rig({"camera": CAM, "joint": [{"name": "b"}]}).on_stop == "torque_off"
    with pytest.raises(RigFileError, match="on_stop = 'limp'"):
        parse_rig({"camera": CAM, "rig": {"on_stop": "limp"}, "joint": [{"name": "b"}]})
    with pytest.raises(RigFileError, match="need servo = \"sim\" or \"emulated\""):
        parse_rig({"camera": CAM, "joint": [{"name": "b", "servo": "dynamixel", "port": "/dev/x", "tau": 0.1}]})


def test_the_built_in_hil_rig_puts_a_on_an_ax12a_and_b_on_an_xm430():
    cfg = load_rig("hil")
    a, b = cfg.joint("a"), cfg.joint("b")
    assert (a.model, b.model) == ("ax-12a", "xm430") and a.servo == b.servo == "emulated"
    # a's limits fit the AX-12A's 0..1023 ticks; b's ±5.24 rad would not (1024 ticks cover 5.236 rad)
    assert 0 <= a.zero_tick + a.min / a.rad_per_tick and a.zero_tick + a.max / a.rad_per_tick <= 1023
    assert 1024 * 0.005113 < b.max - b.min


def test_rig_check_finds_every_emulated_servo_through_the_real_driver():
    from rig.tools import check_rig

    r = check_rig(load_rig("hil"))
    assert r["missing"] == []
    assert (r["joints"]["a"]["model_number"], r["joints"]["a"]["protocol"]) == (12, 1.0)
    assert (r["joints"]["b"]["model_number"], r["joints"]["b"]["protocol"]) == (1020, 2.0)
    assert r["camera"]["ok"] and (r["camera"]["width"], r["camera"]["height"]) == (480, 330)


def test_rig_check_of_emulated_servos_beside_a_real_camera_reports_the_camera(tmp_path):
    """Emulated joints with a camera that is not "sim" (here a video file that is not there): the
    servos are found through the driver and the camera is reported missing (it was a KeyError)."""
    import dataclasses

    from rig.tools import check_rig

    cfg = load_rig("hil")
    cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, source=str(tmp_path / "none.mp4")))
    r = check_rig(cfg)
    assert r["joints"]["a"]["present"] and r["joints"]["b"]["present"]
    assert r["joints"]["b"]["servo"] == "emulated" and not r["camera"]["ok"] and r["missing"] == ["camera"]


def test_rig_move_on_the_hil_rig_reaches_the_target_in_real_time():
    from rig.tools import move_joint

    out = move_joint(load_rig("hil"), "b", 2.0)
    assert out["reached"] and abs(out["error"]) <= out["tolerance"]
    assert out["time_s"] >= 2.0 / 4.8 * 0.9  # no faster than the XM430's top speed allows: the wall clock


def test_servo_on_the_hil_rig_reaches_b_1_2_by_the_true_joint():
    # i2j servo --rig hil --model sim --target b=1.2, its loop without the overrun stop: on the
    # shared 2-core machine the compute overruns its 33 ms for many frames (counted, not stopping)
    from controller.servo_loop import build_loop, loop_threads
    from i2j.sensor import JointSensor
    from rig.assembly import open_rig

    loop_threads(1)
    sensor = JointSensor.load("sim")
    with open_rig(load_rig("hil")) as rig:
        res = build_loop(rig, sensor, overrun_streak=None).run({"b": 1.2}, timeout=10.0)
    b = res.summary()["joints"]["b"]
    assert res.reached and b["source"] == "truth" and abs(b["error"]) <= 0.05, b
    assert res.t_end - res.t_start >= abs(b["target"] - b["start"]) / 4.8  # real time


def test_a_short_soak_reports_every_target_and_names_the_missed_ones():
    # the soak's bookkeeping on the real driver: a few seconds of random targets, each either
    # reached (by the true joints), stopped, or listed as missed with how it ended
    from controller.bench_soak import soak

    out = soak(rig="hil", minutes=0.1)
    assert out["targets"] >= 2
    assert out["reached"] + out["stopped"] + len(out["missed"]) >= out["targets"]  # a stopped run may also have arrived
    from controller.bench_soak import CAUSES, STACK, TIMED_OUT

    assert all(m["ended"] in CAUSES for m in out["missed"])
    assert sum(out["missed_by_cause"].values()) == len(out["missed"])
    assert out["stack_failures"] == out["missed_by_cause"][TIMED_OUT] + out["missed_by_cause"][STACK]
    assert out["per_minute"] and out["per_minute"][0]["rss_mb"] > 0
    assert out["every_target_reached_or_stopped_safely"] == (not out["missed"])
    # the event list's figures: each target said once, every event counted
    ev = out["event_counts"]
    assert ev["by_kind"]["target"] >= out["targets"] and sum(ev["by_kind"].values()) == ev["total"]
    assert ev["kept"] + ev["dropped"] == ev["total"] == out["per_minute"][-1]["events_logged"]
