"""A contact sheet: a grid of a data set's images with their labels, to look at data before training."""

from __future__ import annotations

import math
import os
from typing import Sequence

import cv2
import numpy as np

from rig.dataset import Dataset
from rig.errors import DatasetError


def pick_evenly(count: int, n: int) -> list[int]:
    """``n`` indices spread evenly over ``range(count)`` (all of them when ``n >= count``)."""
    if count <= 0:
        return []
    n = min(n, count)
    return sorted({int(round(x)) for x in np.linspace(0, count - 1, n)})


def contact_sheet(
    ds: Dataset,
    indices: Sequence[int] | None = None,
    *,
    n: int = 24,
    cols: int = 6,
    thumb_width: int = 240,
    title: str | None = None,
) -> np.ndarray:
    """Draw a grid of thumbnails, each captioned with its index and joint labels (rad and °).

    Returns an ``[H, W, 3]`` uint8 BGR image.
    """
    if len(ds) == 0:
        raise DatasetError(f"{ds.root} holds no samples: nothing to show")
    idx = list(indices) if indices is not None else pick_evenly(len(ds), n)
    cols = max(1, min(cols, len(idx)))
    rows = math.ceil(len(idx) / cols)
    w0, h0 = ds.image_size()
    tw = thumb_width
    th = max(1, round(tw * h0 / max(w0, 1)))
    cap = 18 + 16 * len(ds.joints)
    top = 34 if title else 0
    sheet = np.full((top + rows * (th + cap), cols * tw, 3), 255, np.uint8)
    if title:
        cv2.putText(sheet, title, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 2, cv2.LINE_AA)
    for k, i in enumerate(idx):
        r, c = divmod(k, cols)
        x, y = c * tw, top + r * (th + cap)
        img = cv2.resize(ds.image(i), (tw, th), interpolation=cv2.INTER_AREA)
        sheet[y : y + th, x : x + tw] = img
        s = ds[i]
        cv2.putText(sheet, f"#{s.index}", (x + 4, y + th + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        for m, j in enumerate(ds.joints):
            q = s.q[j]
            cv2.putText(sheet, f"{j} = {q:+.3f} rad ({math.degrees(q):+.1f} deg)", (x + 4, y + th + 30 + 16 * m),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.42, (40, 40, 40), 1, cv2.LINE_AA)
    return sheet


def write_contact_sheet(ds: Dataset, out: str | os.PathLike, **kw) -> str:
    """Draw :func:`contact_sheet` and write it to ``out`` (PNG or JPEG by extension)."""
    img = contact_sheet(ds, **kw)
    out = os.fspath(out)
    parent = os.path.dirname(out)
    if parent:
        os.makedirs(parent, exist_ok=True)
    if not cv2.imwrite(out, img):
        raise DatasetError(f"could not write {out}: use a .png or .jpg name in a writable folder")
    return out
