"""Joints as the rig has them: a rig of b alone with the shipped ``sim`` model (which reads a and b).

The model's reading of a is ignored and said once in the loop's events (and the recording); a rig
joint the model cannot read is refused before anything moves (one line, exit 2).
"""

import pytest

from controller.rig_sensor import RigSensor, sensor_for_rig
from controller.limits import TargetError
from i2j.cli import main

RIG_B = """
[camera]
source = "sim"
width = 480
height = 330
fps = 30

[[joint]]
name = "b"
servo = "sim"
min = -2.5
max = 2.5
"""
RIG_BC = RIG_B + """
[[joint]]
name = "c"
servo = "sim"
"""


@pytest.fixture(scope="module")
def sim_sensor():
    from i2j.sensor import JointSensor

    return JointSensor.load("sim")


def test_rig_sensor_keeps_the_rig_joints_only(sim_sensor):
    from rig.frame import Frame
    from rig.sim import render

    assert sim_sensor.joints == ["a", "b"]
    assert sensor_for_rig(sim_sensor, ["a", "b"]) is sim_sensor
    s = sensor_for_rig(sim_sensor, ["b"])
    assert isinstance(s, RigSensor) and s.joints == ["b"] and s.ignored == ["a"]
    frame = Frame(render({"a": 0.0, "b": 1.0}), 0.5, 3)
    m, whole = s.measure(frame), sim_sensor.measure(frame)
    assert set(m.q) == set(m.sigma) == {"b"} and m.t == 0.5 and m.frame_index == 3
    assert m.q["b"] == pytest.approx(whole.q["b"], abs=1e-6) and m.sigma["b"] == pytest.approx(whole.sigma["b"])
    assert set(s.blind_zones or {}) <= {"b"} and s.blind_sigma == sim_sensor.blind_sigma
    with pytest.raises(TargetError, match=r"no reading for \['c'\]"):
        sensor_for_rig(sim_sensor, ["b", "c"])


def test_servo_and_replay_on_a_rig_of_b_alone(tmp_path, capsys, sim_sensor):
    from controller.replay import replay
    from rig.telemetry import read_recording

    rig = tmp_path / "b.toml"
    rig.write_text(RIG_B)
    run = tmp_path / "run.rrd"
    code = main(["servo", "--rig", str(rig), "--model", "sim", "--target", "b=1.0", "--record", str(run), "--json"])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert '"reached": true' in out.out
    events = read_recording(run)["events"].values
    said = [e for e in events if "readings of ['a'] are ignored" in e]
    assert len(said) == 1, events
    # the recording holds b alone; replayed with the model of a and b, a is ignored (said once)
    res = replay(run, model=sim_sensor, rig=str(rig))
    assert res.joints == ["b"] and len(res.frames) > 10
    assert sum("readings of ['a'] are ignored" in e for e in res.events) == 1, res.events


def test_a_rig_joint_the_model_cannot_read_is_refused_before_anything_moves(tmp_path, capsys, monkeypatch):
    import rig.assembly

    def no_rig(*a, **k):
        raise AssertionError("the rig was opened")

    monkeypatch.setattr(rig.assembly, "open_rig", no_rig)
    path = tmp_path / "bc.toml"
    path.write_text(RIG_BC)
    for argv in (["servo", "--target", "b=1.0"], ["calibrate", "--out", str(tmp_path / "c.toml")],
                 ["bench", "loop", "--quick"]):
        code = main(argv[:1 + (argv[0] == "bench")] + ["--rig", str(path), "--model", "sim"]
                    + argv[1 + (argv[0] == "bench"):])
        err = capsys.readouterr().err.strip()
        assert code == 2, (argv, err)
        assert len(err.splitlines()) == 1 and "no reading for ['c']" in err, err


def test_calibrate_says_the_readings_it_ignores(sim_sensor):
    from controller.calibrate import calibrate
    from rig.rigfile import parse_rig

    import tomllib

    cfg = parse_rig(tomllib.loads(RIG_B), "b.toml")
    # a window too narrow to excite: refused before anything moves, but the note is made first
    res = calibrate(cfg, sim_sensor, span=(-1.2, -0.9), n_boot=2)
    assert res["names"] == ["b"] and res["notes"] == [
        "the model reads joints ['a', 'b']; this rig wires ['b']: its readings of ['a'] are ignored"]



def test_the_sensor_joint_check_runs_once_per_loop(monkeypatch):
    """``build_loop`` checks the sensor's joints against the rig's once (in ``loop_parts``), with
    the one function replay and calibrate use as well (``unread_joints``)."""
    from types import SimpleNamespace

    import controller.rig_sensor as rs
    from controller.servo_loop import build_loop
    from rig.assembly import open_rig
    from rig.load import load_rig

    assert rs.unread_joints(SimpleNamespace(joints=["b"]), ["a", "b", "c"]) == ["a", "c"]
    assert rs.unread_joints(object(), ["a"]) == []  # a sensor that names no joints reads any
    calls = []
    monkeypatch.setattr(rs, "unread_joints", lambda s, j: calls.append(list(j)) or [n for n in j if n not in s.joints])
    with open_rig(load_rig("sim")) as rig:
        loop = build_loop(rig, SimpleNamespace(joints=["a", "b", "x"], measure=None, blind_sigma=None))
        assert loop.sensor.joints == ["a", "b"] and calls == [["a", "b"]]
        calls.clear()
        with pytest.raises(TargetError, match=r"the rig has \['a', 'b'\]: no reading for \['a'\]"):
            build_loop(rig, SimpleNamespace(joints=["b"], measure=None, blind_sigma=None))
        assert calls == [["a", "b"]]
