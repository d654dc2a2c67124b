"""``sparseposer-daemon record`` keeps what it recorded: a full disk, a failed finish, the terminal closing
(SIGHUP), a kill, a second Ctrl+C while the file is finished. Real files, real signals, the command run as
a process with tests/fake_openvr.py as SteamVR."""
from __future__ import annotations

import gzip
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tracker_daemon.app.errors import UserError
from tracker_daemon.app.record import record
from tracker_daemon.backends.poselog import read_poselog
from tracker_daemon.backends.replay import ReplayBackend

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
WALK = REPO / "examples" / "walk.jsonl.gz"
POSIX = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals / resource limits")

# `record` against the fake SteamVR (six devices); argv: the CLI's arguments. PROFILE (optional) runs first.
FAKE = """import os, signal, sys
sys.path.insert(0, {tests!r})
import fake_openvr as F
vr = F.FakeOpenVR()
for i, (c, s, r) in enumerate([("HMD", "LHR-H", None), ("Controller", "LHR-L", "LeftHand"),
        ("Controller", "LHR-R", "RightHand"), ("GenericTracker", "LHR-T1", None),
        ("GenericTracker", "LHR-T2", None), ("GenericTracker", "LHR-T3", None)]):
    vr.connect(i, F.FakeDevice(c, s, r))
sys.modules["openvr"] = vr
{profile}
from tracker_daemon.app.entry import main
sys.exit(main(sys.argv[1:]))
"""


def _start(tmp_path: Path, out: Path, *extra: str, profile: str = "") -> tuple[subprocess.Popen, Path]:
    script = tmp_path / "rec.py"
    script.write_text(FAKE.format(tests=str(TESTS), profile=profile))
    p = subprocess.Popen([sys.executable, str(script), "record", "--out", str(out), *extra], cwd=REPO,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    m = re.match(r"recording to (\S+) \(renamed to (\S+) at the end\)", line)
    assert m, (line, p.stderr.read() if p.poll() is not None else "")
    assert m.group(2) == str(out)
    return p, Path(m.group(1))


@POSIX
@pytest.mark.parametrize("name", ["s.jsonl", "s.jsonl.gz"])
def test_a_full_disk_keeps_the_frames_written_before_it(tmp_path, name):
    """Writes fail with EFBIG past 200 KB (RLIMIT_FSIZE, as ENOSPC would): the frames before are kept, a
    finished log (gzip: its trailer written), and the one line says how many and where."""
    out = tmp_path / "o" / name
    code = ("import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
            "resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, resource.RLIM_INFINITY)); "
            "from tracker_daemon.app.entry import main; sys.exit(main(sys.argv[1:]))")
    r = subprocess.run([sys.executable, "-c", code, "record", "--log", str(WALK), "--out", str(out)], cwd=REPO,
                       capture_output=True, text=True, timeout=120, check=False)  # (a pipe: not limited)
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "File too large" in err[0] and str(out) in err[0], err
    kept = int(re.search(r"its first (\d+) frames are kept in", err[0]).group(1))
    if name.endswith(".gz"):
        gzip.decompress(out.read_bytes())  # a finished stream: the trailer's CRC and size check
    log = read_poselog(out)  # whole, strict
    walk = read_poselog(WALK)
    assert 100 < kept == len(log.frames) < len(walk.frames)
    assert [f.t for f in log.frames] == pytest.approx([f.t for f in walk.frames[:kept]], abs=1e-6)
    assert out.stat().st_size <= 200_000 and [q.name for q in out.parent.iterdir()] == [name]


def test_a_failed_finish_keeps_the_partial_file(tmp_path):
    """The rename at the end fails (a folder took the target's name meanwhile): the recording stays in its
    visible temporary file, finished and readable, and the error says where."""
    out = tmp_path / "r.jsonl.gz"
    b = ReplayBackend(WALK, realtime=True, loop=True)
    b.open()
    stop = threading.Event()
    threading.Timer(0.5, lambda: (out.mkdir(), stop.set())).start()
    with pytest.raises(UserError) as e:
        record(b, out, rate_hz=60.0, stop=stop, source="test")
    b.close()
    partial = [q for q in tmp_path.iterdir() if q.name.endswith(".partial")]
    assert len(partial) == 1 and partial[0].name.startswith("r.jsonl.gz.")
    msg = str(e.value)
    assert "\n" not in msg and str(out) in msg and f"kept in {partial[0]}" in msg
    gzip.decompress(partial[0].read_bytes())
    assert len(read_poselog(partial[0]).frames) >= 5


@POSIX
def test_closing_the_terminal_finishes_the_recording(tmp_path):
    """SIGHUP (the terminal closed) stops `record` as Ctrl+C does: the log is finished and renamed into place."""
    out = tmp_path / "h.jsonl.gz"
    p, partial = _start(tmp_path, out)
    time.sleep(0.5)
    p.send_signal(signal.SIGHUP)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 0, stderr
    assert f"wrote {out}" in stdout
    assert len(read_poselog(out).frames) >= 5 and not partial.exists()
    assert [q.name for q in tmp_path.iterdir() if "h.jsonl" in q.name] == ["h.jsonl.gz"]


def test_a_killed_recording_leaves_a_readable_partial_file(tmp_path):
    """Killed (or crashed) mid-recording: the visible temporary file it announced holds a readable start (the
    stream is flushed, for gzip sync-flushed, every few seconds); the target name never appears."""
    out = tmp_path / "k.jsonl.gz"
    p, partial = _start(tmp_path, out)
    try:
        assert not partial.name.startswith(".") and partial.parent == out.parent
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # until a flush after the first frames (FLUSH_S)
            if partial.exists() and read_poselog(partial, on_error="skip").frames:
                break
            time.sleep(0.2)
    finally:
        p.kill()
        p.communicate(timeout=30)
    log = read_poselog(partial, on_error="skip")  # as far as it goes (a warning for the cut-off end)
    assert log.header["source"] == "openvr" and len(log.frames) >= 1
    assert not out.exists()


@POSIX
def test_a_second_ctrl_c_while_finishing_keeps_the_recording(tmp_path):
    """Ctrl+C, then Ctrl+C again while the file is being finished (here: as its fsync starts, a real SIGINT to
    itself): the finish completes and the log is kept."""
    out = tmp_path / "c.jsonl.gz"
    profile = ("def hook(frame, event, arg, sent=[]):\n"
               "    if event == 'c_call' and arg is os.fsync and not sent:\n"
               "        sent.append(1); os.kill(os.getpid(), signal.SIGINT)\n"
               "sys.setprofile(hook)")
    p, partial = _start(tmp_path, out, profile=profile)
    time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 0, stderr
    assert "finishing" in stderr and f"wrote {out}" in stdout
    assert len(read_poselog(out).frames) >= 5 and not partial.exists()


def test_defer_signals_holds_a_ctrl_c_until_the_block_ends():
    """The signal is held inside the block and delivered to the handler that was in place once it ends."""
    from tracker_daemon.files.atomic import DeferSignals

    got: list[str] = []

    def handler(signum, frame):
        got.append(signal.Signals(signum).name)

    old = signal.signal(signal.SIGINT, handler)
    try:
        with DeferSignals("x"):
            signal.raise_signal(signal.SIGINT)
            time.sleep(0.01)
            got.append("finished")
        assert got == ["finished", "SIGINT"] and signal.getsignal(signal.SIGINT) is handler
    finally:
        signal.signal(signal.SIGINT, old)


@pytest.mark.skipif(not hasattr(signal, "SIGHUP"), reason="SIGHUP is POSIX's")
def test_a_closing_terminal_stops_once_and_nohup_is_kept():
    """A closing terminal sends SIGHUP more than once: the second was taken for an impatient second Ctrl+C
    (KeyboardInterrupt, the statistics and the BVH unwritten). And under nohup (SIGHUP ignored) the daemon
    must not start stopping when the terminal closes."""
    from tracker_daemon.app.session import SignalStop

    stops: list[int] = []
    old = signal.signal(signal.SIGHUP, signal.SIG_DFL)
    try:
        try:
            with SignalStop(lambda: stops.append(1)) as s:
                signal.raise_signal(signal.SIGHUP)
                signal.raise_signal(signal.SIGHUP)
                signal.raise_signal(signal.SIGTERM)
                time.sleep(0.01)
        except KeyboardInterrupt:
            pytest.fail("a repeated SIGHUP or SIGTERM was taken for a second Ctrl+C")
        assert s.received == "SIGHUP" and stops == [1]
        with pytest.raises(KeyboardInterrupt):  # a second Ctrl+C still means now
            with SignalStop(lambda: None):
                signal.raise_signal(signal.SIGINT)
                signal.raise_signal(signal.SIGINT)
                time.sleep(0.01)
        signal.signal(signal.SIGHUP, signal.SIG_IGN)  # nohup
        with SignalStop(lambda: stops.append(2)):
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            signal.raise_signal(signal.SIGHUP)
        assert stops == [1]
    finally:
        signal.signal(signal.SIGHUP, old)


def test_a_ctrl_c_held_through_a_failed_finish_does_not_hide_the_failure():
    """A second Ctrl+C held while a finish failed was delivered as KeyboardInterrupt in place of the failure:
    `record` then said it wrote the log while the old file stood and the recording sat in its .partial."""
    from tracker_daemon.files.atomic import DeferSignals

    def stop_now(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGINT, stop_now)
    try:
        try:
            with pytest.raises(PermissionError):
                with DeferSignals("x"):
                    signal.raise_signal(signal.SIGINT)
                    time.sleep(0.01)
                    raise PermissionError(13, "the target is open in another program")
        except KeyboardInterrupt:
            pytest.fail("the held Ctrl+C went up in place of the finish's failure")
        with pytest.raises(KeyboardInterrupt):  # a finish that worked: the Ctrl+C is delivered
            with DeferSignals("x"):
                signal.raise_signal(signal.SIGINT)
                time.sleep(0.01)
    finally:
        signal.signal(signal.SIGINT, old)
