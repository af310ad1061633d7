"""Import of the publisher's photographs (the "ccr" format of data/ccr-real).

The publisher's folder holds ``imgs/N.jpg`` and a tab-separated ``labels.csv`` with no header:
``./dataset/N.jpg<TAB>angle_a_deg<TAB>angle_b_deg``. The path column does not match where the
images lie; N is taken from it and ``imgs/N.jpg`` is read. Angles are in degrees and are stored
in radians (× π/180) as joints ``a`` and ``b``. The photographs carry no timestamps, so ``t`` is
empty; sample index ``N - 1`` is photograph ``N`` (acquisition order is kept).

The publisher's data set: repository ``Shayan-Sepahvand/cooperative-continuum-arm``, folder
``dataset/`` (999 images; cite the CRV 2024 paper).
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import cv2

from rig.dataset import DatasetWriter
from rig.errors import DatasetError

JOINTS = ("a", "b")
_NAME = re.compile(r"(\d+)\.(jpg|jpeg|png)$", re.IGNORECASE)


def read_ccr_labels(src: str | os.PathLike) -> list[tuple[int, float, float]]:
    """Parse the publisher's ``labels.csv``: a list of ``(N, a_rad, b_rad)`` in file order."""
    src = Path(src)
    path = src / "labels.csv"
    if not path.is_file():
        raise DatasetError(f"{path} is missing: {src} is not a folder of the publisher's format (imgs/ and labels.csv)")
    out: list[tuple[int, float, float]] = []
    seen: dict[int, int] = {}
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        cols = line.split("\t")
        where = f"{path} line {n}"
        if len(cols) != 3:
            raise DatasetError(f"{where}: {len(cols)} tab-separated columns, expected 3 (path, angle_a_deg, angle_b_deg)")
        m = _NAME.search(cols[0].strip())
        if not m:
            raise DatasetError(f"{where}: cannot take the image number from {cols[0]!r}")
        number = int(m.group(1))
        if number in seen:
            raise DatasetError(f"{where}: image {number} repeats line {seen[number]}")
        seen[number] = n
        vals = []
        for name, text in zip(("angle_a_deg", "angle_b_deg"), cols[1:]):
            try:
                v = float(text)
            except ValueError:
                raise DatasetError(f"{where}: {name} {text!r} is not a number") from None
            if not math.isfinite(v):
                raise DatasetError(f"{where}: {name} {text!r} is not finite")
            vals.append(math.radians(v))
        out.append((number, vals[0], vals[1]))
    if not out:
        raise DatasetError(f"{path} holds no labels")
    return out


def import_ccr(src: str | os.PathLike, out: str | os.PathLike, *, progress: bool = False) -> int:
    """Convert the publisher's folder ``src`` into an i2j data set at ``out``; returns the count.

    Resumable: an interrupted import picks up after the last stored sample.
    """
    src = Path(src)
    rows = read_ccr_labels(src)
    meta = {
        "source": {"format": "ccr", "path_name": src.name, "note": "index N-1 is the publisher's image N.jpg"},
        "rig": "ccr-real (Sepahvand et al., CRV 2024)",
        "camera": {"model": "Logitech C615", "published_size": [480, 330]},
        "units": "rad",
    }
    with DatasetWriter(out, JOINTS, meta) as w:
        start = len(w)
        it = rows[start:]
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="import", unit="img", initial=start, total=len(rows))
        for number, a, b in it:
            img_path = src / "imgs" / f"{number}.jpg"
            img = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
            if img is None:
                what = "missing" if not img_path.exists() else "unreadable"
                raise DatasetError(f"{img_path} is {what}; {len(w)} samples were imported and are kept — "
                                   "fix the file and run the import again to resume")
            w.append(img, {"a": a, "b": b}, None, None)
        return len(w)
