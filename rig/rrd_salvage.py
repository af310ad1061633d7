"""Reading a damaged ``.rrd`` around its damage: the file's message framing, walked and resynchronised.

A Rerun 0.41 ``.rrd`` is a 12-byte header (``RRF2``, the writer's version, options) and then a
stream of framed messages, each ``kind: u64 | length: u64 | payload`` (little-endian; kind 1 a
store's info, 2 a chunk of data, 3 a blueprint activation, 0 the end, whose payload is the
manifest; a 32-byte footer follows it). Rerun's reader stops at the first message it cannot decode
and, where a frame header is garbage, reads nothing after it. Here:

- :func:`walk` splits the bytes into messages; where a header is garbage (a kind that does not
  exist, a length past the end, or a length after which no header follows) it skips ahead to the
  next position where two headers chain (a header, and another one where its length says the
  next begins, or the end of the file), and reports the bytes skipped;
- :func:`salvage` decodes the walked data messages in segments, each segment a small ``.rrd`` of the
  header, every store-info message and the segment's messages; a segment that does not decode
  is halved until the messages that do not decode are alone, and those are reported lost.

The format carries no checksum: a flipped byte inside a value (a pixel of a JPEG, a float of a
column) decodes and is not detected. What is detected is what Rerun's decoder refuses and what
breaks the framing.
"""

from __future__ import annotations

import os
import struct
import tempfile
from dataclasses import dataclass
from typing import Callable

HEADER = 12
KINDS = (0, 1, 2, 3)  # end, store info, chunk, blueprint activation
_PATTERNS = [struct.pack("<Q", k) for k in (1, 2, 3)]


@dataclass(frozen=True)
class Message:
    """One framed message: its byte ``offset`` in the file, ``kind`` and payload ``length``."""

    offset: int
    kind: int
    length: int

    @property
    def end(self) -> int:
        return self.offset + 16 + self.length


def _header(data: bytes, p: int) -> Message | None:
    """The message whose frame header is at ``p``, or None where none can be (a kind that does not
    exist, a length beyond the end of the data)."""
    if p + 16 > len(data):
        return None
    kind, length = struct.unpack_from("<QQ", data, p)
    if kind not in KINDS or p + 16 + length > len(data):
        return None
    return Message(p, kind, length)


def _chains(data: bytes, m: Message) -> bool:
    """Whether a header follows ``m`` where its length says (or the data ends there)."""
    return m.end == len(data) or _header(data, m.end) is not None


def _resync(data: bytes, start: int) -> int:
    """The first position from ``start`` where a store-info, chunk or blueprint header chains;
    ``len(data)`` if none."""
    p = start
    while True:
        found = [i for i in (data.find(pat, p) for pat in _PATTERNS) if i >= 0]
        if not found:
            return len(data)
        p = min(found)
        m = _header(data, p)
        if m is not None and _chains(data, m):
            return p
        p += 1


def walk(data: bytes) -> tuple[list[Message], list[tuple[int, int]]]:
    """The messages of an ``.rrd``'s bytes up to its end message (which is not listed), and the
    byte ranges ``[start, end)`` skipped where the framing broke."""
    msgs: list[Message] = []
    skipped: list[tuple[int, int]] = []
    p = HEADER
    while p + 16 <= len(data):
        m = _header(data, p)
        if m is None:
            q = _resync(data, p + 1)
            skipped.append((p, q))
            p = q
            continue
        if m.kind == 0:  # the end: its payload is the manifest, the footer follows
            break
        if not _chains(data, m):
            q = _resync(data, p + 1)
            if q < m.end:  # a header inside the message's claimed extent chains: its length is wrong
                skipped.append((p, q))
                p = q
                continue
            msgs.append(m)  # the message is whole; what follows it, up to the next header, is not
            skipped.append((m.end, q))
            p = q
            continue
        msgs.append(m)
        p = m.end
    return msgs, skipped


def _segment_file(data: bytes, preamble: list[Message], seg: list[Message]) -> str:
    """A temporary ``.rrd`` of the header, the store-info messages and ``seg``; its path."""
    fd, path = tempfile.mkstemp(suffix=".rrd", prefix="i2j-salvage-")
    with os.fdopen(fd, "wb") as f:
        f.write(data[:HEADER])
        for m in preamble + seg:
            f.write(data[m.offset:m.end])
    return path


def salvage(data: bytes, msgs: list[Message], decode: Callable[[str], object], opens: Callable[[str], bool], *,
            whole_failed: bool = False) -> tuple[list, list[tuple[int, int]]]:
    """Decode every message of ``data`` (an ``.rrd``'s bytes, walked into ``msgs`` by :func:`walk`)
    that decodes.

    ``decode(path)`` reads a small ``.rrd`` and returns what it read, raising on a message it
    cannot decode; ``opens(path)`` says whether a small ``.rrd`` of store-info messages opens (a
    damaged one is left out of every segment). ``whole_failed``: the caller decoded the whole file
    already and it failed, so the data messages are not tried all together again (their halves
    first). Returns ``(results, lost)``: the results of the segments that decoded, in file order,
    and the byte ranges ``[start, end)`` of the messages that did not."""
    preamble, lost = [], []
    for m in (m for m in msgs if m.kind == 1):
        path = _segment_file(data, [], [m])
        try:
            (preamble if opens(path) else lost).append(m)
        finally:
            os.unlink(path)
    lost = [(m.offset, m.end) for m in lost]
    chunks = [m for m in msgs if m.kind != 1]
    todo = [chunks[len(chunks) // 2:], chunks[:len(chunks) // 2]] if whole_failed and len(chunks) > 1 else [chunks]
    results: list[tuple[int, object]] = []
    while todo:
        seg = todo.pop()
        if not seg:
            continue
        path = _segment_file(data, preamble, seg)
        try:
            results.append((seg[0].offset, decode(path)))
        except Exception:
            if len(seg) == 1:
                lost.append((seg[0].offset, seg[0].end))
            else:
                todo += [seg[len(seg) // 2:], seg[:len(seg) // 2]]
        finally:
            os.unlink(path)
    return [r for _, r in sorted(results, key=lambda x: x[0])], sorted(lost)
