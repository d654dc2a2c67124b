"""The `run` and `bench` commands as processes: missing calibration, bad configs and outputs, SIGTERM,
overrides, the frame-rate check and a blocked console."""
from __future__ import annotations

import io
import json
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from osc_collector import OSCCollector  # noqa: E402

from calibration.file import write_calibration  # noqa: E402
from tracker_daemon.app.cli import build_parser  # noqa: E402
from tracker_daemon.app.config import ConfigError, DaemonConfig  # noqa: E402
from tracker_daemon.app.errors import UserError  # noqa: E402
from tracker_daemon.app.options import config_from_args  # noqa: E402
from tracker_daemon.app.session import build_daemon, calibrate_from_stream  # noqa: E402
from tracker_daemon.app.status import StatusLine  # noqa: E402
from tracker_daemon.backends.replay import ReplayBackend  # noqa: E402
from tracker_daemon.engines.onnx_engine import OnnxPoseEngine  # noqa: E402
from tracker_daemon.stats import TickStats  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
WALK = REPO / "examples" / "walk.jsonl.gz"


def _calibrated_walk(realtime=False):
    b = ReplayBackend(WALK, realtime=realtime, on_error="skip")
    b.open()
    cal, _ = calibrate_from_stream(b)
    return b, cal


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "tracker_daemon.app.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=120, **kw)


def test_run_without_calibration_says_how_to_make_one(tmp_path):
    r = _cli("run", "--log", str(WALK), "--engine", "ik", "--calibration", str(tmp_path / "none.yaml"))
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "sparseposer-daemon calibrate" in err[0] and "none.yaml" in err[0]


def test_run_bad_config_is_one_line(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("ouputs: []\n")
    r = _cli("run", "--config", str(f), "--engine", "ik")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "c.yaml: ouputs: unknown key" in r.stderr


def test_unwritable_outputs_are_refused_before_the_run(tmp_path):
    """A folder or a file in the way of --stats-json / --bvh-out / bench --json / record --out: one line,
    at once (not after the session), nothing left behind."""
    b, cal = _calibrated_walk()
    b.close()
    calf = write_calibration(cal, tmp_path / "cal.yaml")
    folder = tmp_path / "a folder"
    folder.mkdir()
    run = ["run", "--log", str(WALK), "--calibration", str(calf), "--engine", "ik", "--output", "none", "--quiet"]
    cases = [
        (run + ["--stats-json", str(folder)], "stats_json (--stats-json) " + str(folder) + ": is a folder, not a file"),
        (run + ["--bvh-out", str(calf / "x.bvh")], f"{calf} is a file, not a folder"),
        (["bench", "--log", str(WALK), "--engine", "ik", "--json", str(folder)], "--json " + str(folder) + ": is a folder"),
        (["bench", "--log", str(WALK), "--json", str(tmp_path / "b.json"), "--rate", "30"],
         "rate_hz 30 differs from the model's frame rate 60 Hz"),
        (["bench", "--log", str(WALK), "--engine", "ik", "--json", str(tmp_path / "b.json"), "--threads", "0"],
         "threads: must be at least 1"),
        (["record", "--log", str(WALK), "--out", str(folder)], "record: error: --out " + str(folder) + ": is a folder"),
    ]
    for argv, msg in cases:
        r = _cli(*argv)
        err = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(err) == 1 and msg in err[0], (argv, r.stderr)
        assert "frames" not in r.stdout  # refused before any tick ran
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a folder", "cal.yaml"]
    assert list(folder.iterdir()) == []


@pytest.mark.skipif(sys.platform == "win32", reason="SIGTERM to a child is POSIX-only (the daemon handles it)")
def test_run_stops_cleanly_on_sigterm_with_final_statistics(tmp_path):
    b, cal = _calibrated_walk()
    b.close()
    calf = write_calibration(cal, tmp_path / "cal.yaml")
    stats = tmp_path / "stats.json"
    with OSCCollector() as rx:
        p = subprocess.Popen(
            [sys.executable, "-m", "tracker_daemon.app.cli", "run", "--log", str(WALK), "--realtime", "--engine", "ik",
             "--calibration", str(calf), "--output", f"vmc:127.0.0.1:{rx.port}", "--stats-json", str(stats),
             "--bvh-out", str(tmp_path / "run.bvh")],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        rx.wait_for(30, timeout=60)
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    s = json.loads(stats.read_text())
    assert s["stopped_by"] == "SIGTERM" and s["ticks"] >= 30
    assert {"p50", "p99", "max"} <= set(s["tick_ms"])
    assert "tick latency" in out and "frames" in out
    assert (tmp_path / "run.bvh").exists()


def test_command_line_overrides_the_config(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("engine: ik\nrate_hz: 72\noutputs:\n  - kind: vmc\n")
    p = build_parser()
    a = p.parse_args(["run", "--config", str(f), "--log", str(WALK), "--fast", "--vrchat-host", "10.0.0.5",
                      "--trackers", "hip,left_foot,right_foot", "--rate", "90"])
    cfg = config_from_args(a)
    assert cfg.engine == "ik" and cfg.rate_hz == 90 and cfg.backend == "replay" and cfg.realtime is False
    assert [(o.kind, o.host) for o in cfg.outputs] == [("vmc", "127.0.0.1"), ("vrchat", "10.0.0.5")]
    assert cfg.outputs[1].options["trackers"] == "hip,left_foot,right_foot"
    a = p.parse_args(["run", "--output", "vrchat:192.168.0.9:9001", "--output", "vmc"])
    cfg = config_from_args(a)
    assert [(o.kind, o.host, o.port) for o in cfg.outputs] == [("vrchat", "192.168.0.9", 9001), ("vmc", "127.0.0.1", None)]
    assert config_from_args(p.parse_args(["run", "--output", "none"])).outputs == []
    with pytest.raises(ConfigError, match="trackers"):
        config_from_args(p.parse_args(["run", "--trackers", "hip,tail"]))


def test_tick_rate_must_match_the_models_frame_rate(onnx_model, tmp_path):
    engine = OnnxPoseEngine(onnx_model["dir"])
    walk = Path(__file__).resolve().parents[1] / "examples" / "walk.jsonl.gz"
    cfg = DaemonConfig(backend="replay", log=str(walk), rate_hz=90.0, outputs=[])
    with pytest.raises(UserError, match=r"rate_hz 90 differs from the model's frame rate 60 Hz"):
        build_daemon(cfg, calibration=None, backend=ReplayBackend(walk), engine=engine)


def test_a_blocked_console_does_not_stall_the_tick():
    """Windows' QuickEdit mode blocks console writes while the user selects text."""
    release = threading.Event()
    entered = threading.Event()

    class BlockedConsole(io.StringIO):
        def write(self, s):
            entered.set()
            release.wait()  # blocked until the test lets go: for as long as the user selects
            return super().write(s)

    st = TickStats()
    st.start()
    for i in range(100):
        st.add_tick(1.0, 0.5, now=i / 60)
    console = BlockedConsole()
    status = StatusLine(stream=console, quiet=False, plain_interval_s=0.0)

    def ticks():
        for k in range(5):
            status.update(st, {"hmd": "ok"}, now=1e9 + k)

    loop = threading.Thread(target=ticks, daemon=True)
    loop.start()
    loop.join(timeout=30)  # a synchronous write would hold the loop here until the timeout
    try:
        assert entered.wait(timeout=30)  # the console write did happen, and is blocked
        assert not loop.is_alive()  # the ticks went on (all five returned) while the console was blocked
    finally:
        release.set()
    status.flush()
    assert "Hz" in console.getvalue()


def test_a_closing_console_stops_the_loop_and_waits_for_the_files():
    """Windows ends a process as soon as its console control handler returns from CTRL_CLOSE_EVENT (the
    window closed), LOGOFF or SHUTDOWN. SignalStop's handler stops the loop and returns only once the ``with``
    block (where the commands write their files) has finished; Ctrl+C and Ctrl+Break go to the signals.
    The handler's logic, called as Windows would call it, from a thread of its own."""
    import threading
    import time

    from tracker_daemon.app.session import SignalStop

    stopped = threading.Event()
    sig = SignalStop(stopped.set)
    assert sig.console_event(0) is False and sig.console_event(1) is False  # CTRL_C, CTRL_BREAK
    assert not stopped.is_set() and sig.received is None
    order: list[str] = []
    answered: list[bool] = []
    with sig:
        windows = threading.Thread(target=lambda: answered.append(sig.console_event(2)))
        windows.start()
        assert stopped.wait(5)  # the loop is told to stop at once
        time.sleep(0.2)  # the command finishes its work: the statistics, the BVH, a recording
        assert windows.is_alive()  # Windows is held meanwhile
        order.append("files written")
    windows.join(5)
    assert answered == [True] and order == ["files written"] and sig.received == "CTRL_CLOSE_EVENT"


def test_record_stops_on_its_event_and_keeps_the_log(tmp_path):
    """``record`` in real time (the daemon's pacer) until its stop event: the log is committed whole."""
    import threading

    from tracker_daemon.app.record import record
    from tracker_daemon.backends.poselog import read_poselog
    from tracker_daemon.backends.replay import ReplayBackend

    b = ReplayBackend(WALK, realtime=True, loop=True)
    b.open()
    stop = threading.Event()
    threading.Timer(0.5, stop.set).start()
    s = record(b, tmp_path / "r.jsonl.gz", rate_hz=60.0, stop=stop, source="test")
    b.close()
    log = read_poselog(tmp_path / "r.jsonl.gz")
    assert 5 <= s["frames"] == len(log.frames) <= 60 and 0.4 <= s["seconds"] < 5  # (~30 at 60 Hz, fewer on a busy machine)
    ts = [f.t for f in log.frames]
    assert all(b >= a for a, b in zip(ts, ts[1:]))  # in order (a late deadline may find the same log frame again)


@pytest.mark.skipif(sys.platform == "win32", reason="SIGTERM to a child is POSIX-only (the daemon handles it)")
def test_record_keeps_the_recording_on_sigterm(tmp_path):
    """``record`` stopped by a signal, not only by Ctrl-C's KeyboardInterrupt: the log is moved into place."""
    import time

    out = tmp_path / "session.jsonl.gz"
    code = ("import sys; from tracker_daemon.app import record as r; from tracker_daemon.backends.replay import "
            "ReplayBackend as R; from tracker_daemon.app.session import SignalStop; import threading; "
            f"b = R({str(WALK)!r}, realtime=True, loop=True); b.open(); e = threading.Event(); "
            "print('ready', flush=True)\n"
            "with SignalStop(e.set) as s:\n"
            f"    x = r.record(b, {str(out)!r}, stop=e)\n"
            "print(s.received, x['frames'], flush=True)")
    p = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "ready"
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    out_text, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    received, frames = out_text.split()
    from tracker_daemon.backends.poselog import read_poselog

    assert received == "SIGTERM" and int(frames) == len(read_poselog(out).frames) >= 20
