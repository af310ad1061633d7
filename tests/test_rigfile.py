import pytest

from rig.errors import RigFileError
from rig.load import load_rig
from rig.rigfile import parse_rig

GOOD = """
[camera]
source = 0
width = 1080
height = 720
fps = 30

[[joint]]
name = "b"
servo = "dynamixel"
port = "/dev/ttyUSB0"
id = 1
model = "ax-12a"
baudrate = 1000000
rad_per_tick = 0.005113
zero_tick = 512
min = -5.2
max = 5.2

[gripper]
port = "/dev/ttyACM0"
"""


def test_good_file(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text(GOOD)
    rig = load_rig(p)
    assert rig.joint_names == ["b"] and rig.camera.source == 0 and rig.camera.fps == 30.0
    j = rig.joint("b")
    assert j.model == "ax-12a" and j.zero_tick == 512 and j.max == 5.2
    assert rig.gripper.port == "/dev/ttyACM0"


@pytest.mark.parametrize(
    "change, message",
    [
        (("fps = 30", "fps = 30\nexposure = 3"), r"\[camera\]: unknown key\(s\) \['exposure'\]"),
        (("id = 1", "id = 1\ncolour = 1"), r"unknown key\(s\) \['colour'\]"),
        (('model = "ax-12a"', 'model = "mx-64"'), r"model = 'mx-64'; choose one of"),
        (("min = -5.2", "min = 6.0"), r"min = 6.0 must be below max = 5.2"),
        (("id = 1", "id = 300"), r"id = 300 is outside"),
        (('servo = "dynamixel"', 'servo = "magic"'), r"servo = 'magic'"),
        (("id = 1", 'id = "one"'), r"id = 'one' must be int"),
        (("id = 1", "id = 1\noffset = 0.1"), r"describe a simulated servo"),
        (('port = "/dev/ttyACM0"', 'baud = 9600'), r"\[gripper\]: unknown key"),
    ],
)
def test_bad_files_are_refused(tmp_path, change, message):
    p = tmp_path / "rig.toml"
    p.write_text(GOOD.replace(*change))
    with pytest.raises(RigFileError, match=message):
        load_rig(p)


def test_sim_joint_keys():
    rig = parse_rig({"camera": {"source": "sim"}, "joint": [{"name": "b", "servo": "sim", "offset": 0.1, "tau": 0.2}]})
    assert rig.joint("b").sim_value("offset") == 0.1 and rig.joint("b").sim_value("gain") == 1.0
    with pytest.raises(RigFileError, match="tau = -1.0 must be > 0"):
        parse_rig({"joint": [{"name": "b", "servo": "sim", "tau": -1}]})
    with pytest.raises(RigFileError, match="backlash = -0.1 must be ≥ 0"):
        parse_rig({"joint": [{"name": "b", "servo": "sim", "backlash": -0.1}]})


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(RigFileError, match="does not exist; pass --rig sim"):
        load_rig(tmp_path / "nope.toml")
    (tmp_path / "bad.toml").write_text("[camera\n")
    with pytest.raises(RigFileError, match="not valid TOML"):
        load_rig(tmp_path / "bad.toml")
    (tmp_path / "nojoint.toml").write_text("[camera]\nsource = 0\n")
    with pytest.raises(RigFileError, match="at least one"):
        load_rig(tmp_path / "nojoint.toml")


def test_tick_defaults_follow_the_servo_model():
    import math

    ax = parse_rig({"joint": [{"name": "b", "servo": "sim", "model": "ax-12a"}]}).joint("b")
    assert ax.rad_per_tick == pytest.approx(math.radians(300) / 1024, rel=1e-4) and ax.zero_tick == 512
    x = parse_rig({"joint": [{"name": "b", "servo": "sim", "model": "xm430"}]}).joint("b")
    assert x.rad_per_tick == pytest.approx(2 * math.pi / 4096) and x.zero_tick == 2048
    given = parse_rig({"joint": [{"name": "b", "servo": "sim", "model": "xl430", "rad_per_tick": 0.003,
                                  "zero_tick": 100}]}).joint("b")
    assert given.rad_per_tick == 0.003 and given.zero_tick == 100


def test_rigfile_imports_nothing_of_the_simulator():
    """rig.sim builds its default rig from rig.rigfile: rig.rigfile (the format) must not import
    rig.sim back, at module level or inside a function; load_rig("sim") lives in rig.load."""
    import ast

    from conftest import ROOT

    tree = ast.parse((ROOT / "rig" / "rigfile.py").read_text())
    mods = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    mods += [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module]
    assert not [m for m in mods if m == "rig.sim" or m.startswith("rig.sim.")], mods
    assert load_rig("sim").joint_names == ["a", "b"]


def test_rig_faces():
    import rig

    assert rig.load_rig is load_rig and rig.open_rig.__module__ == "rig.assembly"
    assert callable(rig.Dataset)
