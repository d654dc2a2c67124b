"""The daemon's loop: statistics, the status line, FK of one frame, frame validation, the IK engine
and the BVH recorder."""
from __future__ import annotations

import io
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from osc_collector import OSCCollector  # noqa: E402

from tracker_daemon.app.session import calibrate_from_stream  # noqa: E402
from tracker_daemon.app.status import StatusLine  # noqa: E402
from tracker_daemon.backends.replay import ReplayBackend  # noqa: E402
from tracker_daemon.daemon import Daemon, validate_frame  # noqa: E402
from tracker_daemon.engines.ik_engine import IKPoseEngine  # noqa: E402
from tracker_daemon.kinematics import fk, quat  # noqa: E402
from tracker_daemon.kinematics.fk import forward_kinematics_frame  # noqa: E402
from tracker_daemon.kinematics.skeleton import (  # noqa: E402
    JOINT_NAMES,
    N_JOINTS,
    PARENTS,
    REFERENCE_OFFSETS,
)
from tracker_daemon.outputs import make_output  # noqa: E402
from tracker_daemon.stats import LatencyHistogram, TickStats, host_steal_seconds, rss_bytes  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
WALK = REPO / "examples" / "walk.jsonl.gz"



def test_latency_histogram_percentiles_and_fixed_memory():
    h = LatencyHistogram()
    rng = np.random.default_rng(1)
    x = rng.gamma(2.0, 0.8, 20000)
    for v in x:
        h.add(float(v))
    for q in (50, 99):
        assert h.percentile(q) == pytest.approx(np.percentile(x, q), abs=0.02)
    assert h.max == pytest.approx(x.max())
    assert h.counts.nbytes < 100_000


def test_status_line_and_summary():
    st = TickStats()
    st.start()
    for i in range(100):
        st.add_tick(1.0 + 0.01 * i, 0.5, now=i / 60)
    buf = io.StringIO()
    status = StatusLine(stream=buf, quiet=False)
    status.update(st, {"hmd": "ok", "lhand": "lost"}, now=1e9)
    status.flush()  # written by a background thread; flush() waits for nobody
    line = buf.getvalue()
    assert line.count("\n") == 1 and "60.0 Hz" in line and "p99" in line and "lhand lost" in line
    q = io.StringIO()
    StatusLine(stream=q, quiet=True).update(st, {}, now=1e9)
    assert q.getvalue() == ""
    s = st.summary()
    json.dumps(s)  # JSON-able, no NaN
    assert s["ticks"] == 100 and s["tick_ms"]["p50"] == pytest.approx(1.5, abs=0.02)
    assert s["wake_late_ms"] == {"p50": None, "p99": None, "max": None, "samples": 0}  # nothing paced
    for ms in (0.02, 0.03, 0.05, 4.0):
        st.late.add(ms)
    late = st.summary()["wake_late_ms"]
    assert late["samples"] == 4 and late["p50"] == pytest.approx(0.03, abs=0.011) and late["max"] == 4.0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/statm: Linux only")
def test_rss_is_read_on_linux():
    r = rss_bytes()
    assert r is not None and 10 * 2**20 < r < 10 * 2**30


def test_host_steal_is_the_eighth_column_of_the_cpu_line(tmp_path):
    """The steal column of /proc/stat's first line, in seconds; None where the line has no such column (kernels
    before 2.6.11) or the file is not there (Windows, macOS)."""
    stat = tmp_path / "stat"
    stat.write_text("cpu  64766 0 6830 168610 267 0 217 5565 0 0\ncpu0 32000 0 3400 84000 130 0 100 2800 0 0\n")
    if hasattr(os, "sysconf"):
        assert host_steal_seconds(stat) == pytest.approx(5565 / os.sysconf("SC_CLK_TCK"))
    stat.write_text("cpu  64766 0 6830 168610 267 0 217\n")
    assert host_steal_seconds(stat) is None
    assert host_steal_seconds(tmp_path / "missing") is None
    if sys.platform.startswith("linux"):
        a = host_steal_seconds()
        assert a is not None and 0 <= a <= host_steal_seconds()


# --------------------------------------------------------------------------- frames, engine, BVH


def test_fk_of_one_frame_equals_the_reference_fk():
    rng = np.random.default_rng(2)
    for _ in range(5):
        loc = quat.normalize(rng.normal(size=(N_JOINTS, 4)))
        root = rng.normal(size=3)
        p1, q1 = fk.forward_kinematics(loc, root, REFERENCE_OFFSETS, PARENTS)
        p2, q2 = forward_kinematics_frame(loc, root, REFERENCE_OFFSETS)
        assert np.allclose(p1, p2, atol=1e-12) and np.allclose(q1, q2, atol=1e-12)


class NaNEngine(IKPoseEngine):
    """The real IK engine, made to go bad every few frames (tests the wire guard): a NaN joint, a whole NaN
    pose, an exception."""

    def __init__(self):
        super().__init__()
        self.n = 0

    def infer(self, sp, sr):
        self.n += 1
        loc = np.array(super().infer(sp, sr), dtype=float)
        if self.n % 5 == 0:
            loc[7] = np.nan
        if self.n % 11 == 0:
            loc[:] = np.nan
        if self.n % 13 == 0:
            raise RuntimeError("boom")
        return loc


def _calibrated_walk(realtime=False):
    b = ReplayBackend(WALK, realtime=realtime, on_error="skip")
    b.open()
    cal, _ = calibrate_from_stream(b)
    return b, cal


def test_nan_never_reaches_the_wire():
    b, cal = _calibrated_walk()
    with OSCCollector() as rx:
        outs = [make_output("vmc", "127.0.0.1", rx.port), make_output("vrchat", "127.0.0.1", rx.port)]
        d = Daemon(b, cal, NaNEngine(), outs, paced=False)
        d.run(max_ticks=120)
        pk = rx.wait_for(240, timeout=5)
    assert len(pk) == 240  # every tick sent something (the last good pose where the engine failed)
    for p in pk:
        for m in p.messages:
            assert all(math.isfinite(a) for a in m.args if isinstance(a, float))
    assert d.stats.dropped_frames > 0


def test_validate_frame_rejects_bad_frames():
    b, cal = _calibrated_walk()
    d = Daemon(b, cal, IKPoseEngine(), [], paced=False)
    r = d.step()
    f = r.frame
    assert validate_frame(f) is None
    f.world_positions = f.world_positions.copy()
    f.world_positions[3, 1] = np.inf
    assert validate_frame(f) == "not finite"


def test_ik_engine_follows_the_protocol():
    eng = IKPoseEngine()
    eng.set_skeleton(REFERENCE_OFFSETS)
    from tracker_daemon.kinematics.skeleton import SPARSE_JOINTS, Skeleton

    tp, tr = Skeleton().tpose()
    tp = tp + [0, 0.95, 0]
    sp = np.tile(tp[SPARSE_JOINTS], (64, 1, 1))
    sr = np.tile(tr[SPARSE_JOINTS], (64, 1, 1))
    loc = eng.infer(sp, sr)
    assert loc.shape == (N_JOINTS, 4)
    pos, _ = fk.forward_kinematics(loc, tp[0], REFERENCE_OFFSETS, PARENTS)
    assert np.abs(pos - tp).max() < 0.02  # T-pose sensors -> T-pose body


def test_bvh_out_round_trip(tmp_path):
    from tracker_daemon.motion.bvh import read_bvh
    from tracker_daemon.outputs.bvh_recorder import BVHRecorder

    b, cal = _calibrated_walk()
    rec = BVHRecorder()
    d = Daemon(b, cal, IKPoseEngine(), [], paced=False, recorder=rec)
    d.run(max_ticks=30)
    out = rec.write(tmp_path / "o.bvh", 60.0)
    m = read_bvh(out)
    assert m.names == list(JOINT_NAMES) and m.n_frames == 30
    assert m.frame_time == pytest.approx(1 / 60, abs=1e-6)
    # positions rebuilt from the BVH (cm) match what was sent (m)
    pos_bvh, _ = fk.forward_kinematics(m.rotations[-1], m.positions[-1, 0], m.offsets, m.parents)
    fr = rec.frames[-1]
    pos, _ = fk.forward_kinematics(fr[0].astype(float), fr[1].astype(float), cal.skeleton.offsets, PARENTS)
    assert np.abs(pos_bvh / 100.0 - pos).max() < 1e-3


# --------------------------------------------------------------------------- the command


class _FlippingIK(IKPoseEngine):
    """The IK engine, its answer negated on every other tick (the same rotations: q and -q)."""

    def __init__(self) -> None:
        super().__init__()
        self.n = 0

    def infer(self, sparse_pos, sparse_rot):
        self.n += 1
        local = super().infer(sparse_pos, sparse_rot)
        return -local if self.n % 2 else local


def test_the_stream_keeps_one_hemisphere_from_tick_to_tick():
    b, cal = _calibrated_walk()
    d = Daemon(b, cal, _FlippingIK(), [], paced=False)
    frames = []
    d.on_tick = lambda r: frames.append(r.frame.local_rotations.copy()) if r.frame is not None else None
    d.run(max_ticks=200)
    q = np.array(frames)
    assert len(q) > 150
    assert (np.einsum("tij,tij->ti", q[1:], q[:-1]) >= 0).all()


def test_status_line_fits_the_terminal_it_redraws_on(monkeypatch):
    """On a terminal the line is cut one column short of its width: a line that wraps makes "\\r" redraw only
    its last row, and the status scrolls a row every redraw (Windows' console is 120 columns, the full line
    with six devices 120-123). The devices come before the frame count, so the cut takes the count first."""

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    st = TickStats()
    st.start()
    for i in range(100):
        st.add_tick(1.0, 0.5, now=i / 60)
    devices = {"hmd": "ok", "lhand": "ok", "rhand": "held", "hip": "ok", "lfoot": "ok", "rfoot": "lost"}
    drawn = {}
    for columns in (80, 120, 300):
        monkeypatch.setenv("COLUMNS", str(columns))
        term = Terminal()
        status = StatusLine(stream=term, quiet=False)
        status.update(st, devices, now=1e9)
        status.flush()
        drawn[columns] = term.getvalue()
        assert drawn[columns].startswith("\r") and len(drawn[columns]) - 1 <= columns - 1
    assert "rfoot lost" in drawn[120] and "frames" not in drawn[120]  # cut from the end: the count went first
    assert drawn[300].rstrip().endswith("frames 100") and "rfoot lost" in drawn[300]
    assert len(drawn[80]) - 1 == 79 and drawn[300].startswith(drawn[80])


def test_the_daemon_reads_the_replay_ahead_once_a_tick_has_sent():
    # The replay's frames for the next poll are decoded after the send (Daemon.step calls its prefetch),
    # not in the next tick's poll: after k ticks the replay has answered k frames and decoded two more.
    from test_replay import _CountedFrames

    from tracker_daemon.backends.poselog import read_poselog
    from tracker_daemon.backends.replay import AHEAD

    _, cal = _calibrated_walk()
    frames = _CountedFrames(read_poselog(WALK, on_error="skip").frames[:200])
    b = ReplayBackend(frames, realtime=False)
    with OSCCollector() as rx:
        d = Daemon(b, cal, IKPoseEngine(), [make_output("vmc", "127.0.0.1", rx.port)], paced=False)
        for k in range(1, 31):
            assert d.step() is not None
            assert frames.taken == k + AHEAD
        d.close()
