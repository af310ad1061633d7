import math

import numpy as np
import pytest

from rig.ccr import import_ccr, read_ccr_labels
from rig.dataset import Dataset
from rig.errors import DatasetError

pytestmark = pytest.mark.real_data

SETPOINTS_DEG = [544.92, 562.50, 571.38, 615.24, 633.99]


def test_import_gives_800_samples_in_radians(ccr_real):
    ds = Dataset(ccr_real)
    assert len(ds) == 800
    assert ds.joints == ["a", "b"]
    assert ds.image_size() == (480, 330)
    a = np.degrees(ds.labels()[:, 0])
    b = np.degrees(ds.labels()[:, 1])
    # joint a: one of five set-points, constant over blocks; joint b: about [-300, 300] deg
    for v in np.unique(np.round(a, 2)):
        assert min(abs(v - s) for s in SETPOINTS_DEG) < 0.01
    assert len(np.unique(np.round(a, 2))) == 5
    assert np.all(np.round(a[400:], 2) == 633.99)
    assert -301 < b.min() < -280 and 280 < b.max() < 301
    # images 1-400 in blocks of a's set-points 615.24, 571.38, 562.50, 544.92
    blocks = [np.median(a[k * 100 : (k + 1) * 100]) for k in range(4)]
    np.testing.assert_allclose(blocks, [615.24, 571.38, 562.50, 544.92], atol=0.01)
    assert all(math.isnan(s.t) and math.isnan(s.q_true["b"]) for s in ds)


def test_import_keeps_order_and_pixels(ccr_real, ccr_real_src):
    import cv2

    ds = Dataset(ccr_real)
    rows = read_ccr_labels(ccr_real_src)
    assert [n for n, _, _ in rows[:3]] == [1, 2, 3]
    assert ds[0].q["b"] == pytest.approx(rows[0][2])
    np.testing.assert_array_equal(ds.image(41), cv2.imread(str(ccr_real_src / "imgs" / f"{rows[41][0]}.jpg")))


def test_bad_publisher_folder(tmp_path):
    with pytest.raises(DatasetError, match="labels.csv is missing"):
        read_ccr_labels(tmp_path)
    (tmp_path / "labels.csv").write_text("./dataset/1.jpg\t1.0\n")
    with pytest.raises(DatasetError, match="line 1: 2 tab-separated columns"):
        read_ccr_labels(tmp_path)
    (tmp_path / "labels.csv").write_text("./dataset/1.jpg\t1.0\tx\n")
    with pytest.raises(DatasetError, match="angle_b_deg 'x' is not a number"):
        read_ccr_labels(tmp_path)


def test_missing_image_keeps_what_was_imported(tmp_path):
    import cv2

    src = tmp_path / "src"
    (src / "imgs").mkdir(parents=True)
    for n in (1, 2):
        cv2.imwrite(str(src / "imgs" / f"{n}.jpg"), np.full((10, 12, 3), 100 * n, np.uint8))
    (src / "labels.csv").write_text("".join(f"./dataset/{n}.jpg\t{n}.0\t{-n}.0\n" for n in (1, 2, 3)))
    with pytest.raises(DatasetError, match=r"3.jpg is missing; 2 samples were imported"):
        import_ccr(src, tmp_path / "out")
    cv2.imwrite(str(src / "imgs" / "3.jpg"), np.zeros((10, 12, 3), np.uint8))
    assert import_ccr(src, tmp_path / "out") == 3  # resumes
    ds = Dataset(tmp_path / "out")
    assert ds[2].q["a"] == pytest.approx(math.radians(3.0))
