import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from rig.dataset import Dataset, DatasetWriter
from rig.errors import DatasetError

from conftest import ROOT, make_image


def _write(root, n=5, joints=("a", "b")):
    with DatasetWriter(root, joints, {"seed": 3}) as w:
        for i in range(n):
            q = {j: 0.1 * i + k for k, j in enumerate(joints)}
            w.append(make_image(i), q, {j: v + 0.01 for j, v in q.items()}, t=i / 30)
    return root


def test_round_trip(tmp_path):
    root = _write(tmp_path / "ds")
    ds = Dataset(root, check_images="decode")
    assert len(ds) == 5 and ds.joints == ["a", "b"]
    assert ds.meta["seed"] == 3 and ds.image_size() == (64, 48)
    np.testing.assert_allclose(ds.labels()[:, 1], 1 + 0.1 * np.arange(5))
    np.testing.assert_allclose(ds.labels(true=True)[:, 0], 0.1 * np.arange(5) + 0.01)
    np.testing.assert_allclose(ds.times(), np.arange(5) / 30)
    np.testing.assert_array_equal(ds.image(3), make_image(3))  # PNG is lossless
    header = (root / "labels.csv").read_text().splitlines()[0]
    assert header == "index,file,t,a,a_true,b,b_true"
    info = ds.info()
    assert info["count"] == 5 and info["ranges"]["a"] == [0.0, pytest.approx(0.4)]


def test_unknown_truth_and_time_are_empty(tmp_path):
    with DatasetWriter(tmp_path / "d", ["b"]) as w:
        w.append(make_image(0), {"b": 0.5})
    ds = Dataset(tmp_path / "d")
    assert math.isnan(ds[0].q_true["b"]) and math.isnan(ds[0].t)
    assert (tmp_path / "d" / "labels.csv").read_text().splitlines()[1] == "0,images/000000.png,,0.5,"


def test_resume_appends(tmp_path):
    root = _write(tmp_path / "ds", n=3)
    with DatasetWriter(root, ["a", "b"]) as w:
        assert len(w) == 3
        assert w.append(make_image(9), {"a": 1.0, "b": 2.0}) == 3
    assert len(Dataset(root)) == 4


def test_resume_with_other_joints_refused(tmp_path):
    root = _write(tmp_path / "ds", n=1)
    with pytest.raises(DatasetError, match="holds joints"):
        DatasetWriter(root, ["x"])


def test_append_refuses_bad_input(tmp_path):
    with DatasetWriter(tmp_path / "d", ["b"]) as w:
        with pytest.raises(DatasetError, match="not finite"):
            w.append(make_image(0), {"b": float("nan")})
        with pytest.raises(DatasetError, match="missing"):
            w.append(make_image(0), {"c": 1.0})
        with pytest.raises(DatasetError, match="uint8"):
            w.append(np.zeros((4, 4), np.float32), {"b": 1.0})
    assert len(Dataset(tmp_path / "d")) == 0
    assert list((tmp_path / "d" / "images").iterdir()) == []


def _edit_labels(root, fn):
    p = root / "labels.csv"
    lines = p.read_text().splitlines()
    p.write_text("\n".join(fn(lines)) + "\n")


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda L: L[:2] + [L[2] + ",9"] + L[3:], r"row 3: 8 columns, expected 7"),
        (lambda L: L[:3] + [L[3].replace(",0.2,", ",inf,", 1)] + L[4:], r"row 4: column 'a' holds a non-finite value"),
        (lambda L: L[:3] + [L[3].replace(",0.2,", ",nan,", 1)] + L[4:], r"row 4: column 'a' holds a non-finite"),
        (lambda L: L[:3] + [L[3].replace(",0.2,", ",abc,", 1)] + L[4:], r"row 4: column 'a' holds 'abc', not a number"),
        (lambda L: L + [L[2]], r"row 7: index 1 repeats row 3"),
        (lambda L: [L[0].replace("b_true", "c_true")] + L[1:], r"row 1: header"),
        (lambda L: L[:2] + [L[2].replace(",0.1,", ",,", 1)] + L[3:], r"row 3: column 'a' is empty"),
    ],
)
def test_reader_names_file_and_row(tmp_path, edit, message):
    root = _write(tmp_path / "ds")
    _edit_labels(root, edit)
    with pytest.raises(DatasetError, match=message) as e:
        Dataset(root)
    assert "labels.csv" in str(e.value)


def test_missing_image(tmp_path):
    root = _write(tmp_path / "ds")
    (root / "images" / "000002.png").unlink()
    with pytest.raises(DatasetError, match=r"row 4: image images/000002.png is missing"):
        Dataset(root)


def test_corrupt_image(tmp_path):
    root = _write(tmp_path / "ds")
    (root / "images" / "000001.png").write_bytes(b"\x89PNG not really")
    ds = Dataset(root)  # existence is checked at open, decoding on use
    with pytest.raises(DatasetError, match=r"000001.png of sample 1 is unreadable"):
        ds.image(1)
    with pytest.raises(DatasetError, match="unreadable"):
        Dataset(root, check_images="decode")


def test_missing_meta_and_folder(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        Dataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="meta.json is missing"):
        Dataset(tmp_path / "empty")


def test_cut_line_and_orphan_image_are_healed_on_resume(tmp_path):
    root = _write(tmp_path / "ds", n=3)
    # A crash mid-append: an image without its label, and a label line cut short.
    (root / "images" / "000003.png").write_bytes((root / "images" / "000000.png").read_bytes())
    with open(root / "labels.csv", "a") as f:
        f.write("3,images/000003.png,0.1,0.")
    assert len(Dataset(root)) == 3  # the reader ignores the cut line
    with DatasetWriter(root, ["a", "b"]) as w:
        assert len(w) == 3
        assert not (root / "images" / "000003.png").exists()
        w.append(make_image(7), {"a": 0.0, "b": 0.0})
    ds = Dataset(root, check_images="decode")
    assert [s.index for s in ds] == [0, 1, 2, 3]
    np.testing.assert_array_equal(ds.image(3), make_image(7))


def test_killed_writer_leaves_readable_dataset(tmp_path):
    root = tmp_path / "killed"
    script = textwrap.dedent(
        f"""
        import sys, numpy as np
        sys.path.insert(0, {str(ROOT)!r})
        from rig.dataset import DatasetWriter
        w = DatasetWriter({str(root)!r}, ["b"])
        rng = np.random.default_rng(0)
        i = 0
        while True:
            w.append(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8), {{"b": float(i)}}, t=float(i))
            i += 1
            if i == 5:
                print("ready", flush=True)
        """
    )
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE)
    assert p.stdout.readline().strip() == b"ready"
    time.sleep(0.3)
    p.send_signal(signal.SIGKILL)
    p.wait()
    ds = Dataset(root, check_images="decode")
    n = len(ds)
    assert n >= 5
    np.testing.assert_allclose(ds.labels()[:, 0], np.arange(n))
    labelled = {s.file for s in ds}
    on_disk = {f"images/{p.name}" for p in (root / "images").glob("*.png")}
    assert labelled <= on_disk and len(on_disk - labelled) <= 1  # at most the sample in flight
    with DatasetWriter(root, ["b"]) as w:  # resume heals it
        assert len(w) == n
    assert {f"images/{p.name}" for p in (root / "images").iterdir()} == labelled
