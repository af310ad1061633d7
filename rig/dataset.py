"""The data set on disk: images with their joint labels, written and read.

Layout of a data-set folder (see DESIGN.md)::

    DIR/
      meta.json          joint names, rig, camera, seed, software version
      labels.csv         index,file,t,<joint>,<joint>_true,...
      images/000000.png  one PNG per sample, BGR as OpenCV writes it

``<joint>`` is the label (the commanded value, as the paper stores it), in radians;
``<joint>_true`` the true value where it is known (simulation), empty on a real rig.
``t`` is the capture time in seconds, empty where it is unknown (imported photographs).
``file`` is relative to the data-set folder.

Appending is crash safe: the image is written to a temporary name, flushed and renamed into
place, and only then is its label line appended with one ``write`` and flushed. A crash
therefore loses at most the sample in flight. A label line is never on disk without its image;
an image whose label never made it (a crash between the two steps) is an orphan that the next
writer removes when it resumes, and that the reader ignores.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Mapping, Sequence

import cv2
import numpy as np

from rig.errors import DatasetError

FORMAT_VERSION = 1
BASE_COLUMNS = ("index", "file", "t")
IMAGE_DIR = "images"
_JOINT_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


def _software_version() -> str:
    try:
        from importlib.metadata import version

        return version("i2j")
    except Exception:  # not installed (running from a source tree)
        return "unknown"


def check_joint_names(joints: Sequence[str]) -> list[str]:
    """Return ``joints`` as a list after checking each is a usable column name."""
    joints = list(joints)
    if not joints:
        raise DatasetError("a data set needs at least one joint name")
    for name in joints:
        if not _JOINT_NAME.match(name) or name.endswith("_true") or name in BASE_COLUMNS:
            raise DatasetError(
                f"joint name {name!r} is not allowed: use letters, digits and '_', start with a "
                f"letter, and avoid {BASE_COLUMNS} and the suffix '_true'"
            )
    if len(set(joints)) != len(joints):
        raise DatasetError(f"joint names repeat: {joints}")
    return joints


def header_for(joints: Sequence[str]) -> list[str]:
    cols = list(BASE_COLUMNS)
    for j in joints:
        cols += [j, f"{j}_true"]
    return cols


@dataclass(frozen=True)
class Sample:
    """One labelled image.

    ``q`` holds the label per joint (rad, the commanded value); ``q_true`` the true value (rad),
    NaN where unknown; ``t`` the capture time (s), NaN where unknown.
    """

    index: int
    file: str
    t: float
    q: dict[str, float]
    q_true: dict[str, float]


def _fmt(x: float | None) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return ""
    return repr(float(x))


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _write_meta(root: Path, meta: dict) -> None:
    _atomic_write_bytes(root / "meta.json", (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode())


class DatasetWriter:
    """Appends labelled images to a data-set folder; creates it, or resumes it.

    Args:
        root: the data-set folder.
        joints: joint names, in column order.
        meta: extra entries for ``meta.json`` (rig, camera, seed, ...). On resume they must not
            contradict the stored joint names.
        fsync: flush every sample to the disk (on by default; tests of speed may turn it off).

    Use as a context manager; ``append`` returns the new sample's index.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        joints: Sequence[str],
        meta: Mapping | None = None,
        *,
        fsync: bool = True,
    ) -> None:
        self.root = Path(root)
        self.joints = check_joint_names(joints)
        self._fsync = fsync
        self.header = header_for(self.joints)
        labels = self.root / "labels.csv"
        if (self.root / "meta.json").exists() or labels.exists():
            self._resume(meta or {})
        else:
            if self.root.exists() and not self.root.is_dir():
                raise DatasetError(f"{self.root} exists and is not a folder: choose another --out")
            (self.root / IMAGE_DIR).mkdir(parents=True, exist_ok=True)
            self.meta = {
                "format": "i2j-dataset",
                "format_version": FORMAT_VERSION,
                "joints": self.joints,
                "software_version": _software_version(),
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                **dict(meta or {}),
            }
            self.meta["joints"] = self.joints
            _write_meta(self.root, self.meta)
            _atomic_write_bytes(labels, (",".join(self.header) + "\n").encode())
            self._next = 0
        self._f = open(labels, "a", newline="")

    # -- resume -----------------------------------------------------------------------------
    def _resume(self, meta: Mapping) -> None:
        labels = self.root / "labels.csv"
        try:
            stored = json.loads((self.root / "meta.json").read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DatasetError(
                f"cannot resume {self.root}: meta.json is missing or unreadable ({e}); "
                "choose an empty --out folder"
            ) from None
        if list(stored.get("joints", [])) != self.joints:
            raise DatasetError(
                f"cannot resume {self.root}: it holds joints {stored.get('joints')}, this run has "
                f"{self.joints}; choose another --out folder"
            )
        self.meta = stored
        raw = labels.read_bytes() if labels.exists() else b""
        if not raw:
            raw = (",".join(self.header) + "\n").encode()
            _atomic_write_bytes(labels, raw)
        if not raw.endswith(b"\n"):
            # A line cut short by a crash: the sample in flight is lost, the rest kept.
            raw = raw[: raw.rfind(b"\n") + 1]
            with open(labels, "r+b") as f:
                f.truncate(len(raw))
        ds = Dataset(self.root, check_images=True)
        self._next = (max(s.index for s in ds.samples) + 1) if ds.samples else 0
        # Orphan images: written, but their label never arrived. Remove them so that no image
        # lies without its label.
        known = {s.file for s in ds.samples}
        for p in (self.root / IMAGE_DIR).glob("*"):
            rel = f"{IMAGE_DIR}/{p.name}"
            if rel not in known and (p.suffix == ".png" or p.name.endswith(".tmp")):
                p.unlink()
        (self.root / IMAGE_DIR).mkdir(exist_ok=True)
        for k, v in meta.items():
            if k not in self.meta:
                self.meta[k] = v
        _write_meta(self.root, self.meta)

    # -- appending --------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._next

    def append(
        self,
        image: np.ndarray,
        q: Mapping[str, float],
        q_true: Mapping[str, float] | None = None,
        t: float | None = None,
    ) -> int:
        """Store one sample.

        Args:
            image: ``[H, W, 3]`` uint8 BGR.
            q: label per joint name, rad (every joint of the data set).
            q_true: true value per joint name, rad, or None where unknown.
            t: capture time, s, or None.
        Returns:
            the sample's index.
        """
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise DatasetError(
                f"an image to store must be an [H, W, 3] uint8 BGR array, got "
                f"{getattr(image, 'shape', type(image))} {getattr(image, 'dtype', '')}"
            )
        missing = [j for j in self.joints if j not in q]
        extra = [j for j in q if j not in self.joints]
        if missing or extra:
            raise DatasetError(f"labels must name exactly the joints {self.joints}; missing {missing}, unknown {extra}")
        for j in self.joints:
            if not math.isfinite(float(q[j])):
                raise DatasetError(f"label of joint {j!r} is not finite ({q[j]}); nothing was stored")
        index = self._next
        if "image_size" not in self.meta:
            self.meta["image_size"] = [int(image.shape[1]), int(image.shape[0])]
            _write_meta(self.root, self.meta)
        rel = f"{IMAGE_DIR}/{index:06d}.png"
        ok, buf = cv2.imencode(".png", image)
        if not ok:
            raise DatasetError(f"OpenCV could not encode image {index} as PNG")
        path = self.root / rel
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "wb") as f:
            f.write(buf.tobytes())
            f.flush()
            if self._fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
        row = [str(index), rel, _fmt(t)]
        for j in self.joints:
            row += [_fmt(q[j]), _fmt(None if q_true is None else q_true.get(j))]
        self._f.write(",".join(row) + "\n")
        self._f.flush()
        if self._fsync:
            os.fsync(self._f.fileno())
        self._next = index + 1
        return index

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _parse_float(text: str, *, where: str, column: str, allow_empty: bool) -> float:
    if text == "":
        if allow_empty:
            return math.nan
        raise DatasetError(f"{where}: column {column!r} is empty; every sample needs a label")
    try:
        x = float(text)
    except ValueError:
        raise DatasetError(f"{where}: column {column!r} holds {text!r}, not a number") from None
    if not math.isfinite(x):
        raise DatasetError(f"{where}: column {column!r} holds a non-finite value {text!r}; fix or remove the row")
    return x


class Dataset:
    """A data set read from disk and validated.

    Every problem names its file and row: a missing ``meta.json``, a header that does not match
    the joints, a row with the wrong number of columns, a non-finite value, a duplicate index, a
    missing image (checked at open) or an unreadable one (checked by :meth:`image`, or at open
    with ``check_images="decode"``).

    Attributes:
        root: the folder. joints: joint names. meta: ``meta.json`` as a dict.
        samples: list of :class:`Sample` in file order.
    """

    def __init__(self, root: str | os.PathLike, *, check_images: bool | str = True) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root} is not a data-set folder (it does not exist); make one with "
                               "`i2j dataset simulate`, `i2j dataset acquire` or `i2j dataset import`")
        meta_path = self.root / "meta.json"
        try:
            self.meta = json.loads(meta_path.read_text())
        except FileNotFoundError:
            raise DatasetError(f"{meta_path} is missing: {self.root} is not an i2j data set") from None
        except json.JSONDecodeError as e:
            raise DatasetError(f"{meta_path} is not valid JSON ({e})") from None
        if "joints" not in self.meta:
            raise DatasetError(f"{meta_path} names no 'joints'")
        self.joints = check_joint_names(self.meta["joints"])
        labels = self.root / "labels.csv"
        try:
            text = labels.read_text()
        except FileNotFoundError:
            raise DatasetError(f"{labels} is missing") from None
        self.samples = self._parse(labels, text)
        if check_images:
            for i, s in enumerate(self.samples):
                p = self.root / s.file
                if not p.is_file():
                    raise DatasetError(f"{labels} row {i + 2}: image {s.file} is missing")
                if check_images == "decode":
                    self.image(i)

    def _parse(self, labels: Path, text: str) -> list[Sample]:
        if text and not text.endswith("\n"):
            # The last line was cut short by a crash while it was written: it is the sample in
            # flight, and is not part of the data set.
            text = text[: text.rfind("\n") + 1]
        rows = list(csv.reader(io.StringIO(text)))
        if not rows:
            raise DatasetError(f"{labels} is empty: it needs the header {header_for(self.joints)}")
        header = rows[0]
        expected = header_for(self.joints)
        if header != expected:
            raise DatasetError(f"{labels} row 1: header is {header}, expected {expected} for the joints of meta.json")
        samples: list[Sample] = []
        seen: dict[int, int] = {}
        for n, row in enumerate(rows[1:], start=2):
            where = f"{labels} row {n}"
            if not row:
                continue
            if len(row) != len(expected):
                raise DatasetError(f"{where}: {len(row)} columns, expected {len(expected)} ({','.join(expected)})")
            try:
                index = int(row[0])
            except ValueError:
                raise DatasetError(f"{where}: index {row[0]!r} is not an integer") from None
            if index in seen:
                raise DatasetError(f"{where}: index {index} repeats row {seen[index]}")
            seen[index] = n
            file = row[1]
            if not file or os.path.isabs(file) or ".." in Path(file).parts:
                raise DatasetError(f"{where}: file {file!r} must be a path inside the data-set folder")
            t = _parse_float(row[2], where=where, column="t", allow_empty=True)
            q, q_true = {}, {}
            for k, j in enumerate(self.joints):
                q[j] = _parse_float(row[3 + 2 * k], where=where, column=j, allow_empty=False)
                q_true[j] = _parse_float(row[4 + 2 * k], where=where, column=f"{j}_true", allow_empty=True)
            samples.append(Sample(index, file, t, q, q_true))
        return samples

    # -- access -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> Sample:
        return self.samples[i]

    def __iter__(self) -> Iterator[Sample]:
        return iter(self.samples)

    def image(self, i: int) -> np.ndarray:
        """The ``i``-th sample's image, ``[H, W, 3]`` uint8 BGR."""
        s = self.samples[i]
        p = self.root / s.file
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            what = "missing" if not p.exists() else "unreadable (corrupt or not an image)"
            raise DatasetError(f"image {p} of sample {s.index} is {what}; re-acquire or remove its row in labels.csv")
        return img

    def images(self, indices: Iterable[int] | None = None) -> Iterator[np.ndarray]:
        for i in range(len(self)) if indices is None else indices:
            yield self.image(i)

    def labels(self, true: bool = False) -> np.ndarray:
        """Labels as ``[N, J]`` float64 rad in joint order; ``true=True`` for ``<joint>_true`` (NaN where unknown)."""
        key = "q_true" if true else "q"
        return np.array([[getattr(s, key)[j] for j in self.joints] for s in self.samples], dtype=np.float64).reshape(
            len(self.samples), len(self.joints)
        )

    def times(self) -> np.ndarray:
        """Capture times ``[N]``, s (NaN where unknown)."""
        return np.array([s.t for s in self.samples], dtype=np.float64)

    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels, from meta.json or the first image."""
        if "image_size" in self.meta:
            w, h = self.meta["image_size"]
            return int(w), int(h)
        if not self.samples:
            return (0, 0)
        h, w = self.image(0).shape[:2]
        return int(w), int(h)

    def ranges(self) -> dict[str, list[float]]:
        """Per joint ``[lo, hi]`` of the labels, rad."""
        q = self.labels()
        if len(q) == 0:
            return {j: [math.nan, math.nan] for j in self.joints}
        return {j: [float(q[:, k].min()), float(q[:, k].max())] for k, j in enumerate(self.joints)}

    def info(self) -> dict:
        """The summary of ``i2j dataset info --json``."""
        return {
            "path": str(self.root),
            "count": len(self),
            "joints": list(self.joints),
            "image_size": list(self.image_size()),
            "ranges": self.ranges(),
            "has_truth": bool(len(self) and np.isfinite(self.labels(true=True)).any()),
            "source": self.meta.get("source", self.meta.get("rig", "unknown")),
        }
