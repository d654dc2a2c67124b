"""Pose-log format: round trip, gzip by magic bytes, malformed and NaN lines, atomic writes."""
from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from tracker_daemon.backends.base import ButtonEvent, DeviceSample, FrameSample
from tracker_daemon.backends.poselog import (
    FORMAT,
    PoseLogError,
    PoseLogReader,
    PoseLogWriter,
    make_header,
    read_poselog,
    write_poselog,
)


def _frames(n: int = 5) -> list[FrameSample]:
    rng = np.random.default_rng(0)
    out = []
    for k in range(n):
        devs = [
            DeviceSample(0, "HMD", "LHR-AAAA0000", None, rng.normal(size=(3, 4)), True),
            DeviceSample(3, "Controller", "LHR-BBBB1111", "RightHand", rng.normal(size=(3, 4)), k != 2,
                         tracking_result="Running_OutOfRange" if k == 2 else "Running_OK"),
            DeviceSample(5, "GenericTracker", "LHR-CCCC2222", None, rng.normal(size=(3, 4)), True, connected=k < 4),
        ]
        ev = [ButtonEvent(3, "Trigger", True)] if k == 1 else []
        out.append(FrameSample(t=k / 60.0, devices=devs, events=ev))
    return out


def _line(t, matrix="[[1,0,0,0],[0,1,0,1.6],[0,0,1,0]]", extra=""):
    return ('{"t":%s,"devices":[{"index":0,"class":"HMD","serial":"S0","role":null,"matrix":%s,'
            '"pose_valid":true,"connected":true,"tracking_result":"Running_OK"%s}]}' % (t, matrix, extra))


def _write_text(path: Path, lines: list[str]) -> Path:
    header = json.dumps({"format": FORMAT, "version": 1, "rate_hz": 60})
    path.write_text("\n".join([header] + lines) + "\n")
    return path


@pytest.mark.parametrize("name", ["log.jsonl", "log.jsonl.gz"])
def test_round_trip(tmp_path, name):
    frames = _frames()
    p = tmp_path / name
    assert write_poselog(p, frames, header=make_header(source="test", rate_hz=60), decimals=None) == 5
    if name.endswith(".gz"):
        assert p.read_bytes()[:2] == b"\x1f\x8b"
    log = read_poselog(p)
    assert log.header["format"] == FORMAT and log.header["version"] == 1 and log.header["source"] == "test"
    assert len(log.frames) == 5 and log.skipped == 0
    for a, b in zip(frames, log.frames):
        assert a.t == pytest.approx(b.t, abs=1e-6)
        assert a.events == b.events
        for da, db in zip(a.devices, b.devices):
            assert (da.index, da.device_class, da.serial, da.role, da.pose_valid, da.connected, da.tracking_result) == (
                db.index, db.device_class, db.serial, db.role, db.pose_valid, db.connected, db.tracking_result)
            np.testing.assert_array_equal(da.matrix, db.matrix)


def test_decimals_round(tmp_path):
    p = tmp_path / "r.jsonl"
    write_poselog(p, _frames(2), decimals=5)
    a, b = _frames(2)[0].devices[0].matrix, read_poselog(p).frames[0].devices[0].matrix
    assert np.abs(a - b).max() <= 5e-6 and not np.array_equal(a, b)


def test_gzip_detected_by_magic_not_name(tmp_path):
    plain = tmp_path / "x.jsonl"
    write_poselog(plain, _frames(3))
    disguised = tmp_path / "x.log"  # gzip content, no .gz name
    disguised.write_bytes(gzip.compress(plain.read_bytes()))
    assert len(read_poselog(disguised).frames) == 3


def test_malformed_line_names_file_and_line(tmp_path):
    p = _write_text(tmp_path / "bad.jsonl", [_line(0.0), "{not json", _line(0.033)])
    with pytest.raises(PoseLogError) as e:
        read_poselog(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}:3: ") and "not valid JSON" in msg and "\n" not in msg
    assert e.value.line == 3


@pytest.mark.parametrize("bad, words", [
    (_line(0.05, matrix="[[1,0,0],[0,1,0],[0,0,1]]"), "3 rows of 4"),
    (_line('"x"'), "timestamp"),
    (_line(0.05, extra=',"pose_valid":1').replace('"pose_valid":true,', ''), "pose_valid"),
    ('{"t":0.05,"devices":[{"class":"HMD","matrix":[]}]}', "index"),
    (_line(-1.0), "back in time"),
    ('[1,2,3]', "object"),
])
def test_malformed_kinds(tmp_path, bad, words):
    p = _write_text(tmp_path / "bad.jsonl", [_line(0.0), bad])
    with pytest.raises(PoseLogError, match=words) as e:
        read_poselog(p)
    assert e.value.line == 3


def test_skip_mode_counts(tmp_path):
    p = _write_text(tmp_path / "skip.jsonl", [_line(0.0), "garbage", _line(0.016), "", '{"t":', _line(0.033)])
    log = read_poselog(p, on_error="skip")
    assert [f.t for f in log.frames] == [0.0, 0.016, 0.033]
    assert log.skipped == 2 and log.skipped_lines == [3, 6]


def test_nan_and_inf_are_invalid_poses_not_errors(tmp_path):
    p = _write_text(tmp_path / "nan.jsonl", [
        _line(0.0),
        _line(0.016, matrix="[[NaN,0,0,0],[0,1,0,1.6],[0,0,1,0]]"),
        _line(0.033, matrix="[[1,0,0,Infinity],[0,1,0,-Infinity],[0,0,1,0]]"),
        _line(0.05),
    ])
    log = read_poselog(p)
    assert [f.devices[0].pose_valid for f in log.frames] == [True, False, False, True]
    assert [f.devices[0].ok for f in log.frames] == [True, False, False, True]
    assert log.invalid_poses == 2


def test_nan_timestamp_is_malformed(tmp_path):
    p = _write_text(tmp_path / "nant.jsonl", [_line(0.0), _line("NaN")])
    with pytest.raises(PoseLogError, match="finite") as e:
        read_poselog(p)
    assert e.value.line == 3
    assert len(read_poselog(p, on_error="skip").frames) == 1


def test_integer_beyond_any_float_is_malformed_not_a_crash(tmp_path):
    huge = "1" + "0" * 400  # valid JSON, no float holds it
    p = _write_text(tmp_path / "big.jsonl", [_line(0.0), _line(huge), _line(0.033, matrix=f"[[{huge},0,0,0],[0,1,0,1.6],[0,0,1,0]]")])
    with pytest.raises(PoseLogError, match="out of range") as e:
        read_poselog(p)
    assert e.value.line == 3 and "\n" not in str(e.value) and "big.jsonl" in str(e.value)
    log = read_poselog(p, on_error="skip")
    assert len(log.frames) == 1 and log.skipped == 2


@pytest.mark.parametrize("first, words", [
    ('{"t":0,"devices":[]}', "header"),
    ('{"format":"sparseposer-poselog","version":2}', "version 2 is not supported"),
    ("", "empty file"),
])
def test_bad_header_always_raises(tmp_path, first, words):
    p = tmp_path / "h.jsonl"
    p.write_text(first + ("\n" + _line(0.0) if first else ""))
    with pytest.raises(PoseLogError, match=words):
        read_poselog(p, on_error="skip")


def test_missing_file_one_line(tmp_path):
    with pytest.raises(PoseLogError, match="cannot open"):
        read_poselog(tmp_path / "nope.jsonl")


def test_writer_is_atomic(tmp_path):
    p = tmp_path / "a.jsonl.gz"
    write_poselog(p, _frames(2))
    before = p.read_bytes()
    with pytest.raises(RuntimeError):
        with PoseLogWriter(p) as w:
            w.write(_frames(1)[0])
            raise RuntimeError("boom")
    assert p.read_bytes() == before
    assert [q.name for q in tmp_path.iterdir()] == ["a.jsonl.gz"]  # no temp file left behind
    w = PoseLogWriter(p)
    w.write(_frames(1)[0])
    assert p.read_bytes() == before  # nothing visible before close
    w.close()
    assert len(read_poselog(p).frames) == 1


def test_reader_streams(tmp_path):
    p = tmp_path / "s.jsonl"
    write_poselog(p, _frames(4))
    with PoseLogReader(p) as r:
        assert r.header["format"] == FORMAT
        assert next(r).t == 0.0
        assert len(list(r)) == 3


@pytest.mark.parametrize("name", ["c.jsonl", "c.jsonl.gz"])
def test_a_flushed_recording_cut_off_reads_as_far_as_it_got(tmp_path, name):
    """A recording (``flush_s``) lives in a visible ``.partial`` file and is flushed (gzip: Z_SYNC_FLUSH);
    the file as a crash would leave it, cut off after the flush, reads up to there with on_error="skip"
    (the replay's default: `run --log`, `record --log`), and strictly not at all for gzip."""
    p = tmp_path / name
    w = PoseLogWriter(p, header=make_header(source="test"), flush_s=3600.0)
    assert w.tmp.name.startswith(name + ".") and w.tmp.name.endswith(".partial") and w.tmp.parent == tmp_path
    frames = _frames(5)
    w.write_all(frames[:3])
    w.flush()
    w.write_all(frames[3:])  # in the compressor / the buffer: lost in a crash
    crashed = tmp_path / "crashed"
    crashed.write_bytes(w.tmp.read_bytes() + (b"\x12\x34" if name.endswith(".gz") else b'{"t":0.1,"dev'))
    log = read_poselog(crashed, on_error="skip")
    assert [f.t for f in log.frames] == pytest.approx([f.t for f in frames[:3]], abs=1e-6)
    assert not p.exists()
    assert w.close() == p and len(read_poselog(p).frames) == 5
    assert sorted(q.name for q in tmp_path.iterdir()) == sorted(["crashed", name])  # the .partial renamed
