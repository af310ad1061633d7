"""``i2j servo``, ``i2j demo`` and the bench's hostile camera, through their real entry points."""

import json
import math

import numpy as np
import pytest

from i2j.cli import main


@pytest.fixture(scope="module")
def sim_model():
    from i2j.errors import CheckpointError
    from i2j.sensor import resolve_model_path

    try:
        resolve_model_path("sim")
    except CheckpointError as e:
        pytest.skip(f"the shipped sim model is absent: {e}")
    return "sim"


def test_servo_refuses_a_target_outside_the_limits_with_exit_2(capsys):
    assert main(["servo", "--rig", "sim", "--model", "sim", "--target", "b=9"]) == 2
    err = capsys.readouterr().err
    assert "b=9" in err and "outside the joint's limits [-5.24, 5.24]" in err
    assert main(["servo", "--rig", "sim", "--model", "sim", "--target", "b=oops"]) == 2
    assert main(["servo", "--rig", "sim", "--model", "sim", "--target", "z=1"]) == 2


def test_servo_reaches_a_target_and_writes_its_recording(sim_model, tmp_path, capsys):
    from rig.telemetry import read_recording

    rrd = tmp_path / "servo.rrd"
    code = main(["servo", "--rig", "sim", "--model", sim_model, "--target", "a=10.3,b=-1.0",
                 "--record", str(rrd), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["reached"] is True
    assert set(out) >= {"reached", "frames", "joints"}
    for n in ("a", "b"):
        assert set(out["joints"][n]) >= {"target", "final", "error", "settle_s", "overshoot"}
    assert out["design"]["b"]["pm_deg"] >= 45 and out["design"]["b"]["gm_db"] >= 6
    assert len(read_recording(rrd)["estimate/q"]) == out["frames"]


def test_servo_that_cannot_reach_in_time_exits_1(sim_model, capsys):
    code = main(["servo", "--rig", "sim", "--model", sim_model, "--target", "b=-5.0", "--timeout", "0.2", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 1 and out["reached"] is False


def test_demo_names_its_recording(sim_model, tmp_path):
    from controller.demo import run_demo

    out = run_demo(record=str(tmp_path / "demo.rrd"), n_targets=2)
    assert out["targets"] == 2 and out["reached"] and out["open_with"] == f"rerun {tmp_path / 'demo.rrd'}"
    assert (tmp_path / "demo.rrd").stat().st_size > 0


def test_perturbed_camera_perturbs_and_bursts():
    from controller.perturbed_camera import PerturbedCamera
    from rig.sim.camera import SimCamera
    from rig.sim.clock import SimClock

    clock = SimClock()
    cam = SimCamera(lambda: {"a": 10.5, "b": 0.5}, clock, 96, 66)
    ref = SimCamera(lambda: {"a": 10.5, "b": 0.5}, SimClock(), 96, 66)
    pc = PerturbedCamera(cam, "gamma_2", seed=1, burst_rate=0.5, burst_frames=3)
    frames = [pc.read() for _ in range(12)]
    plain = [ref.read() for _ in range(12)]
    assert [f.index for f in frames] == [f.index for f in plain]
    assert all(f.image.mean() > p.image.mean() for f, p in zip(frames, plain))  # gamma 2 brightens
    assert pc.stats["bursts"] >= 1 and pc.stats["occluded"] >= 3
    with pytest.raises(ValueError, match="not one of"):
        PerturbedCamera(cam, "blur")


def test_bench_loop_runs_on_a_rig_file_with_simulated_parts_only(tmp_path, capsys):
    from conftest import ROOT
    from controller.bench_loop import simulated_rig
    from rig.errors import RigFileError

    cfg = simulated_rig(str(ROOT / "examples" / "rigs" / "sim_injected.toml"))
    b = cfg.joint("b")
    assert (b.sim_value("offset"), b.sim_value("gain"), b.sim_value("backlash")) == (0.1, 1.05, 0.15)
    text = (ROOT / "examples" / "rigs" / "sim_injected.toml").read_text()
    real = tmp_path / "real.toml"  # joint b on a Dynamixel servo
    real.write_text(text[:text.rindex("[[joint]]")] + '[[joint]]\nname = "b"\nservo = "dynamixel"\n'
                    'port = "/dev/ttyUSB0"\nid = 2\nmodel = "ax-12a"\nmin = -5.24\nmax = 5.24\n')
    with pytest.raises(RigFileError, match=r"real parts \(b\)"):
        simulated_rig(str(real))
    # through the command line: the refusal is a clear error, exit 2, before anything moves
    assert main(["bench", "loop", "--quick", "--rig", str(real)]) == 2
    assert "real parts" in capsys.readouterr().err
