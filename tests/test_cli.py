import json
import subprocess
import sys

import pytest

from i2j.cli import build_parser, main


def run(*argv):
    return subprocess.run([sys.executable, "-m", "i2j", *argv], capture_output=True, text=True)


def test_version_and_help():
    r = run("--version")
    assert r.returncode == 0 and r.stdout.startswith("i2j ")
    r = run("--help")
    assert r.returncode == 0
    for cmd in ("demo", "dataset", "train", "evaluate", "adapt", "servo", "calibrate", "replay", "rig", "bench"):
        assert cmd in r.stdout


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["nonsense"],
        ["dataset"],
        ["dataset", "info"],
        ["train", "--data", "x"],
        ["servo", "--rig", "sim"],
        ["bench", "everything"],
        ["rig", "move", "--rig", "sim", "--joint", "b", "--q", "abc"],
    ],
)
def test_usage_errors_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2


def test_every_subcommand_has_help(capsys):
    ap = build_parser()
    for argv in (["dataset", "simulate"], ["dataset", "import"], ["evaluate"], ["adapt"], ["replay"],
                 ["rig", "check"], ["calibrate"], ["bench"]):
        with pytest.raises(SystemExit) as e:
            ap.parse_args([*argv, "--help"])
        assert e.value.code == 0


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    r = run("dataset", "info", str(tmp_path / "missing"))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "does not exist" in r.stderr


def test_dataset_info_json(tmp_path):
    from rig.dataset import DatasetWriter
    from conftest import make_image

    with DatasetWriter(tmp_path / "d", ["a", "b"]) as w:
        for i in range(3):
            w.append(make_image(i), {"a": i * 1.0, "b": -i * 1.0})
    r = run("dataset", "info", str(tmp_path / "d"), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["count"] == 3 and info["joints"] == ["a", "b"]
    assert info["image_size"] == [64, 48] and info["ranges"]["b"] == [-2.0, 0.0]


def test_dataset_show_draws_a_sheet(tmp_path):
    import cv2
    from rig.dataset import DatasetWriter
    from conftest import make_image

    with DatasetWriter(tmp_path / "d", ["b"]) as w:
        for i in range(7):
            w.append(make_image(i, 120, 80), {"b": i * 0.5})
    out = tmp_path / "sheet.png"
    assert main(["dataset", "show", str(tmp_path / "d"), "--out", str(out), "--cols", "4"]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] == 4 * 240 and img.shape[0] > 2 * 160


@pytest.mark.real_data
def test_import_and_info_real(ccr_real_src, tmp_path):
    r = run("dataset", "import", "--format", "ccr", str(ccr_real_src), "--out", str(tmp_path / "real"), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["count"] == 800
    r = run("dataset", "info", str(tmp_path / "real"), "--json")
    info = json.loads(r.stdout)
    assert info["count"] == 800 and info["joints"] == ["a", "b"]
    r = run("dataset", "import", "--format", "xyz", str(ccr_real_src), "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "--format 'xyz'" in r.stderr
