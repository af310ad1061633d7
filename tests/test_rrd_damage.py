"""Damaged recordings: a real .rrd of the loop (written by the project's Recorder) with bytes flipped
at several offsets is read around the damage, and the lost ranges are reported.

The chunks are kept to 10 rows (``RERUN_FLUSH_NUM_ROWS``) so every stream spans several messages,
as a long run's do.
"""

from __future__ import annotations

import numpy as np
import pytest

from replay_helpers import record_run
from rig.rrd_salvage import HEADER, walk
from rig.telemetry import IMAGE_PATH, read_recording


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    mp = pytest.MonkeyPatch()
    mp.setenv("RERUN_FLUSH_NUM_ROWS", "10")
    try:
        record_run(path, targets=4, sensor="mock")
    finally:
        mp.undo()
    return path, read_recording(path)


def _held(data: bytes, msgs, m, tmp) -> dict[str, np.ndarray]:
    """What message ``m`` holds alone (path → frames), read from a file of it and the store infos."""
    one = tmp / f"one{m.offset}.rrd"
    one.write_bytes(data[:HEADER] + b"".join(data[x.offset:x.end] for x in msgs if x.kind == 1)
                    + data[m.offset:m.end])
    return {p: s.frames for p, s in read_recording(one).streams.items() if len(s)}


def test_a_clean_recording_has_nothing_lost(clean):
    _path, rec = clean
    assert rec.damaged == [] and rec.lost == [] and not rec.truncated
    assert len(rec["estimate/q"]) > 60


def test_flipped_bytes_lose_their_messages_only(clean, tmp_path):
    from controller.replay import replay

    path, rec = clean
    data = path.read_bytes()
    msgs, skipped = walk(data)
    assert skipped == []
    # data messages of one stream of several frames, away from the ends of the file
    held = {m: _held(data, msgs, m, tmp_path) for m in msgs if m.kind == 2 and m.length < 60_000}
    cands = [m for m, h in held.items() if len(h) == 1 and len(next(iter(h.values()))) >= 5]
    picks = [cands[int(len(cands) * f)] for f in (0.2, 0.45, 0.7)]
    img = next(m for m in msgs if m.kind == 2 and IMAGE_PATH in _held(data, msgs, m, tmp_path)
               and m.offset > picks[0].end)
    bad = bytearray(data)
    bad[picks[0].offset] ^= 0xFF               # a frame header's kind: the framing breaks
    bad[picks[1].offset + 16 + 4] ^= 0xFF      # the head of a payload: the message does not decode
    bad[picks[2].offset + 8 + 2] ^= 0x5A       # a frame header's length
    bad[img.offset + 16 + 2] ^= 0xFF           # a chunk of camera images
    damaged = tmp_path / "damaged.rrd"
    damaged.write_bytes(bytes(bad))

    got = read_recording(damaged)
    for m in picks + [img]:
        assert any(a <= m.offset + 8 < b for a, b in got.damaged), (m, got.damaged)
    want_lost = {}
    for m in picks + [img]:
        for p, f in held.get(m, _held(data, msgs, m, tmp_path)).items():
            want_lost.setdefault(p, set()).update(int(x) for x in f)
    for p, s in rec.streams.items():
        kept = got[p]
        # everything else is read, and read as it was written
        assert set(map(int, s.frames)) - set(map(int, kept.frames)) == want_lost.get(p, set()), p
        if p not in (IMAGE_PATH, "events"):
            ix = np.isin(s.frames, kept.frames)
            np.testing.assert_array_equal(np.nan_to_num(s.values[ix], nan=9e9), np.nan_to_num(kept.values, nan=9e9))
    # the lost ranges: every stream's lost frames, nothing more, with the clean recording's times
    t_of = dict(zip(map(int, rec["estimate/q"].frames), rec["estimate/q"].times))
    spans = [set(range(g["frames"][0], g["frames"][1] + 1)) for g in got.lost]
    assert set().union(*spans) == set().union(*want_lost.values()), got.lost
    for p, frames in want_lost.items():
        assert frames <= set().union(*(sp for sp, g in zip(spans, got.lost) if p in g["paths"])), p
    for g in got.lost:
        assert g["time"] == pytest.approx([t_of[g["frames"][0]], t_of[g["frames"][1]]])

    # replay reads the rest and says which time ranges were lost
    s = replay(damaged).summary()
    assert s["frames"] == len(rec[IMAGE_PATH]) - len(want_lost[IMAGE_PATH])
    assert [list(g["time"]) for g in got.lost] == s["lost"] and "damaged" in s["lost_note"]


def test_a_damaged_payload_is_walked_once_and_not_decoded_whole_twice(clean, tmp_path, monkeypatch):
    """Framing intact, one payload damaged: the whole file's decode fails once; the salvage reads
    the same walk and starts from halves of the data messages, and loses that message only."""
    import rig.rrd_salvage as rs

    path, rec = clean
    data = path.read_bytes()
    msgs, _ = walk(data)
    chunks = [m for m in msgs if m.kind != 1]
    held = {m: _held(data, msgs, m, tmp_path) for m in chunks[len(chunks) // 3:] if m.kind == 2 and m.length < 60_000}
    m = next(m for m, h in held.items() if len(h) == 1 and len(next(iter(h.values()))) >= 5)
    bad = bytearray(data)
    bad[m.offset + 16 + 4] ^= 0xFF  # the head of a payload: the message does not decode
    damaged = tmp_path / "payload.rrd"
    damaged.write_bytes(bytes(bad))
    walks, segments = [], []
    real_walk, real_segment = rs.walk, rs._segment_file
    monkeypatch.setattr(rs, "walk", lambda d: walks.append(1) or real_walk(d))
    monkeypatch.setattr(rs, "_segment_file", lambda d, pre, seg: segments.append(len(seg)) or real_segment(d, pre, seg))
    got = read_recording(damaged)
    assert len(walks) == 1
    assert segments and len(chunks) not in segments  # the whole failed once: not tried again in salvage
    assert got.damaged == [(m.offset, m.end)]
    (p, frames), = held[m].items()
    assert set(map(int, rec[p].frames)) - set(map(int, got[p].frames)) == set(map(int, frames))
