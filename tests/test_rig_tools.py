"""``i2j rig check`` and ``i2j rig move`` on rig files that point to emulated servos and a gripper."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from i2j.cli import main
from rig.sim.dynamixel_emulator import DynamixelEmulator
from rig.sim.gripper_emulator import GripperEmulator


@pytest.fixture
def parts(tmp_path):
    video = tmp_path / "cam.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (80, 60))
    for i in range(5):
        w.write(np.full((60, 80, 3), 40 * i, np.uint8))
    w.release()
    with DynamixelEmulator([(1, "ax-12a"), (2, "ax-12a")]) as ax, DynamixelEmulator([(7, "xm430")]) as xm, \
            GripperEmulator() as grip:
        ax.servo(1).pos = 600
        rig = tmp_path / "rig.toml"
        rig.write_text(f"""
[camera]
source = "{video}"
width = 80
height = 60
fps = 30

[[joint]]
name = "b"
servo = "dynamixel"
port = "{ax.port}"
id = 1
model = "ax-12a"
rad_per_tick = 0.005113
zero_tick = 512
min = -2.0
max = 2.0

[[joint]]
name = "a"
servo = "dynamixel"
port = "{ax.port}"
id = 2
model = "ax-12a"
min = -2.0
max = 2.0

[[joint]]
name = "c"
servo = "dynamixel"
port = "{xm.port}"
id = 7
model = "xm430"
rad_per_tick = 0.0015339807878856412
zero_tick = 0
min = -20.0
max = 20.0

[gripper]
port = "{grip.port}"
""")
        yield {"rig": rig, "ax": ax, "xm": xm, "grip": grip}


def _run(capsys, *argv) -> tuple[int, dict]:
    code = main(list(argv))
    out = capsys.readouterr().out
    return code, json.loads(out)


def test_check_finds_every_part(parts, capsys):
    code, r = _run(capsys, "rig", "check", "--rig", str(parts["rig"]), "--json")
    assert code == 0, r
    assert r["joints"]["b"]["model_number"] == 12 and r["joints"]["b"]["present"]
    assert r["joints"]["b"]["position"] == pytest.approx((600 - 512) * 0.005113)
    assert r["joints"]["c"]["model_number"] == 1020
    assert r["camera"] == {"source": r["camera"]["source"], "ok": True, "width": 80, "height": 60}
    assert r["gripper"]["ok"] and r["missing"] == []
    assert parts["ax"].servo(1).get("torque_enable") == 0  # checking changes nothing


def test_check_reports_every_missing_part(parts, capsys, tmp_path):
    parts["ax"].remove(2)
    parts["xm"].servo(7).set("model_number", 1060)  # someone put an XL430 there
    parts["grip"].silent = True
    code, r = _run(capsys, "rig", "check", "--rig", str(parts["rig"]), "--json")
    assert code == 1
    assert r["joints"]["b"]["present"] is True
    assert r["joints"]["a"]["present"] is False and "does not answer" in r["joints"]["a"]["error"]
    assert r["joints"]["c"]["present"] is False and "model number 1060 (xl430)" in r["joints"]["c"]["error"]
    assert r["camera"]["ok"] is True
    assert r["gripper"]["ok"] is False
    assert r["missing"] == ["joint a", "joint c", "gripper"]


def test_check_readable_output(parts, capsys):
    assert main(["rig", "check", "--rig", str(parts["rig"])]) == 0
    out = capsys.readouterr().out
    assert "joint b: ax-12a id 1" in out and "present (model number 12)" in out and "all parts found" in out


def test_move_within_limits(parts, capsys):
    code, r = _run(capsys, "rig", "move", "--rig", str(parts["rig"]), "--joint", "b", "--q", "-0.3", "--json")
    assert code == 0, r
    assert r["reached"] is True and abs(r["final"] + 0.3) <= r["tolerance"]
    assert parts["ax"].servo(1).get("goal_position") == round(512 - 0.3 / 0.005113)
    assert parts["ax"].servo(1).get("torque_enable") == 0  # released at exit


def test_move_multi_turn_x_series(parts, capsys):
    code, r = _run(capsys, "rig", "move", "--rig", str(parts["rig"]), "--joint", "c", "--q", "-1.0", "--json")
    assert code == 0 and r["reached"] is True
    assert parts["xm"].servo(7).get("operating_mode") == 4


def test_move_refuses_a_target_outside_the_limits(parts, capsys):
    code = main(["rig", "move", "--rig", str(parts["rig"]), "--joint", "b", "--q", "2.5", "--json"])
    err = capsys.readouterr().err
    assert code == 2 and "outside its limits [-2.0, 2.0]" in err
    assert parts["ax"].servo(1).writes == []  # nothing was sent
    code = main(["rig", "move", "--rig", str(parts["rig"]), "--joint", "zz", "--q", "0", "--json"])
    assert code == 2 and "no joint 'zz'" in capsys.readouterr().err


def test_check_and_move_on_the_simulated_rig(capsys):
    code, r = _run(capsys, "rig", "check", "--rig", "sim", "--json")
    assert code == 0 and set(r["joints"]) == {"a", "b"} and r["camera"]["ok"]
    code, r = _run(capsys, "rig", "move", "--rig", "sim", "--joint", "b", "--q", "0.5", "--json")
    assert code == 0 and r["reached"] is True


def test_open_rig_on_emulated_hardware(parts):
    from rig.assembly import open_rig
    from rig.load import load_rig

    with open_rig(load_rig(parts["rig"])) as rig:
        assert set(rig.servos) == {"b", "a", "c"} and rig.truth() is None
        rig.servos["b"].command(0.2)
        assert parts["ax"].servo(1).get("goal_position") == round(512 + 0.2 / 0.005113)
        assert rig.camera.read().image.shape == (60, 80, 3)
        rig.gripper.grip()
        assert parts["grip"].on
    assert parts["ax"].servo(1).get("torque_enable") == 0
