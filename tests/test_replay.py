"""The replay backend (the mock OpenVR): real-time timing, fast mode, loop, events, end."""
from __future__ import annotations

import gzip
import math
import time
from pathlib import Path

import numpy as np
import pytest

from tracker_daemon.app.cli import main
from tracker_daemon.backends.base import ButtonEvent, DeviceSample, FrameSample
from tracker_daemon.backends.poselog import make_header, read_poselog, write_poselog
from tracker_daemon.backends.replay import ReplayBackend

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _log(tmp_path: Path, n: int = 30, rate: float = 60.0, events_at: tuple[int, ...] = (4,)) -> Path:
    frames = []
    for k in range(n):
        m = np.hstack([np.eye(3), np.array([[k * 0.01], [1.6], [0.0]])])
        ev = [ButtonEvent(1, "Trigger", True)] if k in events_at else []
        frames.append(FrameSample(t=100.0 + k / rate, devices=[DeviceSample(0, "HMD", "S", None, m, True)], events=ev))
    p = tmp_path / "r.jsonl.gz"
    write_poselog(p, frames, header=make_header(source="test", rate_hz=rate))
    return p


def _k(frame: FrameSample) -> int:
    return int(round(frame.devices[0].matrix[0, 3] / 0.01))


def test_fast_mode_every_frame_then_none(tmp_path):
    b = ReplayBackend(_log(tmp_path, 10), realtime=False)
    b.open()
    ks = []
    while (f := b.poll()) is not None:
        ks.append(_k(f))
    assert ks == list(range(10))
    assert b.poll() is None and b.ended
    b.close()


def test_fast_mode_loop_keeps_time_increasing(tmp_path):
    b = ReplayBackend(_log(tmp_path, 10), realtime=False, loop=True)
    b.open()
    frames = [b.poll() for _ in range(25)]
    assert [_k(f) for f in frames] == list(range(10)) * 2 + list(range(5))
    ts = np.array([f.t for f in frames])
    assert np.all(np.diff(ts) > 0)
    np.testing.assert_allclose(np.diff(ts), 1 / 60, atol=1e-5)
    assert b.loops == 2
    assert sum(len(f.events) for f in frames) == 3  # the trigger press, once per pass


def test_realtime_with_fake_clock(tmp_path):
    now = [0.0]
    b = ReplayBackend(_log(tmp_path, 30), realtime=True, clock=lambda: now[0])
    b.open()
    f = b.poll()
    assert _k(f) == 0 and f.t == pytest.approx(100.0)
    now[0] = 0.5 / 60  # between frames 0 and 1: still frame 0, its events not repeated
    assert _k(b.poll()) == 0
    now[0] = 5.2 / 60  # stepped over frames 1..5: the event of frame 4 comes with frame 5
    f = b.poll()
    assert _k(f) == 5 and f.events == [ButtonEvent(1, "Trigger", True)]
    assert b.poll().events == []
    now[0] = 29.5 / 60
    assert _k(b.poll()) == 29
    now[0] = 31 / 60  # past the end (last frame + one period)
    assert b.poll() is None and b.ended


def test_realtime_speed(tmp_path):
    now = [0.0]
    b = ReplayBackend(_log(tmp_path, 30), realtime=True, speed=2.0, clock=lambda: now[0])
    b.open()
    now[0] = 5.1 / 60
    assert _k(b.poll()) == 10


def test_realtime_follows_the_log_clock(tmp_path):
    """Against the real monotonic clock: never a frame whose time has not come, never a stale one
    (each answer is the latest frame due when the poll began), in order, to the last frame.
    How late the answers are under load is the daemon benchmark's business, not this test's."""
    n = 30
    b = ReplayBackend(_log(tmp_path, n), realtime=True)
    b.open()
    t0 = time.monotonic()  # after open: the replay's clock started no later than this
    answered = []
    while True:
        before = time.monotonic() - t0
        f = b.poll()
        after = time.monotonic() - t0
        if f is None:
            break
        k = _k(f)
        assert k / 60.0 <= after + 1e-3  # never early
        assert k >= min(n - 1, math.floor(before * 60.0 + 1e-9)) - 1e-9  # never stale
        answered.append(k)
        time.sleep(0.001)
    assert answered == sorted(answered) and answered[-1] == n - 1
    assert time.monotonic() - t0 >= (n - 1) / 60.0  # it ended only after the last frame's time


def test_realtime_loop(tmp_path):
    now = [0.0]
    b = ReplayBackend(_log(tmp_path, 10), realtime=True, loop=True, clock=lambda: now[0])
    b.open()
    now[0] = 12.2 / 60  # second pass, frame 2
    f = b.poll()
    assert _k(f) == 2 and f.t == pytest.approx(100 + 12 / 60, abs=1e-5)


def test_garbage_lines_skipped_and_counted(tmp_path):
    p = _log(tmp_path, 5)
    lines = gzip.decompress(p.read_bytes()).decode().splitlines()
    lines.insert(3, "{broken")
    lines.insert(5, '{"t": 100.05, "devices": [{"index": 0, "class": "HMD", "matrix": [[NaN,0,0,0],[0,1,0,0],[0,0,1,0]]}]}')
    q = tmp_path / "g.jsonl"
    q.write_text("\n".join(lines) + "\n")
    b = ReplayBackend(q, realtime=False)
    b.open()
    frames = []
    while (f := b.poll()) is not None:
        frames.append(f)
    assert len(frames) == 6 and b.skipped == 1 and b.invalid_poses == 1
    assert sum(not fr.devices[0].ok for fr in frames) == 1


def test_replays_the_bundled_example():
    logs = sorted(EXAMPLES.glob("*.jsonl.gz"))
    assert logs, "examples/*.jsonl.gz missing"
    b = ReplayBackend(logs[0], realtime=False)
    b.open()
    f = b.poll()
    assert len(f.devices) == 6
    assert sorted(d.device_class for d in f.devices) == ["Controller", "Controller", "GenericTracker",
                                                          "GenericTracker", "GenericTracker", "HMD"]
    n = 1
    while b.poll() is not None:
        n += 1
    assert n > 600


def test_record_re_records_a_log(tmp_path, capsys):
    src = _log(tmp_path, 12)
    out = tmp_path / "copy.jsonl"
    assert main(["record", "--log", str(src), "--out", str(out)]) == 0
    assert "12 frames" in capsys.readouterr().out
    a_frames, b_frames = read_poselog(src).frames, read_poselog(out).frames
    assert [f.t for f in a_frames] == [f.t for f in b_frames]
    assert sum(len(f.events) for f in b_frames) == 1


class _CountedFrames:
    """A list of frames whose iteration counts the frames taken: what a replay decodes, and when."""

    def __init__(self, frames: list[FrameSample]) -> None:
        self.frames, self.taken = frames, 0

    def __iter__(self):
        for f in self.frames:
            self.taken += 1
            yield f


def _answers(backend: ReplayBackend, now: list[float], steps: list[float], prefetch: bool):
    """(time, k, events) of each poll as the clock moves by ``steps``; with ``prefetch`` after each poll,
    as the daemon calls it, also the frames each poll decoded itself."""
    out, decoded_in_poll = [], []
    backend.open()
    for dt in steps:
        now[0] += dt
        before = backend.source.taken
        f = backend.poll()
        decoded_in_poll.append(backend.source.taken - before)
        out.append(None if f is None else (round(f.t, 9), _k(f), [(e.device_index, e.button) for e in f.events]))
        if prefetch:
            backend.prefetch()
    return out, decoded_in_poll


def test_prefetch_decodes_between_ticks_and_answers_the_same_frames():
    # frames at 60 Hz with a trigger press on some, a clock jump (re-synced) and a looped start; the clock
    # moves a period a tick, twice two (frames stepped over: their events carried)
    frames = []
    for k in range(40):
        m = np.hstack([np.eye(3), np.array([[k * 0.01], [1.6], [0.0]])])
        t = 100.0 + k / 60.0 + (50.0 if k >= 20 else 0.0)
        ev = [ButtonEvent(1, "Trigger", True)] if k % 7 == 3 else []
        frames.append(FrameSample(t=t, devices=[DeviceSample(0, "HMD", "S", None, m, True)], events=ev))
    steps = [0.0] + [1 / 60] * 30 + [2 / 60, 2 / 60] + [1 / 60] * 60
    for loop in (False, True):
        runs = []
        for prefetch in (False, True):
            now = [0.0]
            b = ReplayBackend(_CountedFrames(frames), realtime=True, loop=loop, clock=lambda: now[0])
            runs.append(_answers(b, now, steps, prefetch))
            b.close()
        (plain, _), (ahead, in_poll) = runs
        assert ahead == plain  # the same frames, times and events, with or without reading ahead
        assert any(a is not None and a[2] for a in ahead) and (loop or ahead[-1] is None)
        # read ahead, a poll decodes nothing itself, even when the clock stepped over a frame
        # (the first poll follows open(), which decodes the first frame)
        assert in_poll[1:] == [0] * (len(steps) - 1), in_poll
    # fast mode: the same frames, none decoded by a poll once read ahead
    for prefetch in (False, True):
        b = ReplayBackend(_CountedFrames(frames), realtime=False)
        b.open()
        ks, in_poll = [], []
        while True:
            before = b.source.taken
            f = b.poll()
            in_poll.append(b.source.taken - before)
            if f is None:
                break
            ks.append(_k(f))
            if prefetch:
                b.prefetch()
        assert ks == list(range(40))
        assert (sum(in_poll[1:]) == 0) if prefetch else (sum(in_poll) == 39)

