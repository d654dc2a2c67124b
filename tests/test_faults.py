"""Faults of real devices, replayed through the real daemon: flicker, teleports, absurd positions,
broken rotation blocks, NaN, clocks that jump, a damaged file, trackers swapped since calibration.

Each ends one of two ways (issue 14): a clear message and a clean end with statistics, or a body
that stays close to the clean run's (no per-frame jump over 25 cm), with the loss counted; never
a value over 100 m on the wire.
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import faults as F  # noqa: E402

from tracker_daemon.backends.replay import ReplayBackend  # noqa: E402
from tracker_daemon.engines.onnx_engine import OnnxPoseEngine  # noqa: E402

MAX_JUMP_M = 0.25  # the bound on any joint's per-frame motion under a fault
S = F.serials()
M0 = F.motion_start()


def engine():
    return OnnxPoseEngine(F.REPO / "model" / "default", threads=1)


@pytest.fixture(scope="module")
def tmp(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("faults")


@pytest.fixture(scope="module")
def clean(tmp) -> F.Replay:
    return F.replay(F.clean_log(tmp), engine())


def _sane(run: F.Replay) -> None:
    assert np.all(np.isfinite(run.positions)) and np.all(np.isfinite(run.head))
    assert np.abs(run.positions).max() < 100.0 and np.abs(run.head).max() < 100.0  # metres: no body flung away
    assert F.max_jump(run.positions) <= MAX_JUMP_M


@pytest.mark.parametrize("sensor, every", [(F.PELVIS, 3), (F.PELVIS, 2), (F.RHAND, 3)])
def test_a_device_that_drops_frames_at_any_rate_is_bridged_never_lagged(tmp, clean, caplog, sensor, every):
    caplog.set_level(logging.WARNING)
    log = F.fault_log(tmp, f"flicker_{sensor}_{every}", F.after(M0, every), S[sensor], F.invalid)
    run = F.replay(log, engine())
    _sane(run)
    # Today (before the fix) the pelvis ended metres behind; now the body stays with the clean run's.
    assert F.mean_deviation(run, clean) < 0.02
    assert F.max_deviation(run, clean) < MAX_JUMP_M
    short = F.SHORT[sensor]
    dropped = (F.KEEP_LINES - M0) // every
    assert run.summary["device_losses"][short] >= 0.9 * dropped  # every gap counted
    assert short in run.summary["flickering_devices"]
    assert sum("drops out often" in r.getMessage() for r in caplog.records) == 1  # said once


@pytest.mark.parametrize("name, sensor, frames, change, reason", [
    ("pelvis 50 m away for 0.5 s", F.PELVIS, F.after(M0 + 200, 1, M0 + 230), F.moved((50.0, 0, 0)),
     "out of the room"),
    ("headset at 1e6 m for 0.5 s", F.HMD, F.after(M0 + 200, 1, M0 + 230), F.moved((1e6, 0, 0)), "out of the room"),
    ("controller 1e6 m away for one frame", F.LHAND, F.after(M0 + 200, 1, M0 + 201), F.moved((1e6, 0, 0)),
     "out of the room"),
    ("controller 3 m away for 0.2 s", F.RHAND, F.after(M0 + 200, 1, M0 + 212), F.moved((0.0, 0.0, 3.0)),
     "off the body"),
    ("pelvis 1 m away for one frame", F.PELVIS, F.after(M0 + 200, 1, M0 + 201), F.moved((1.0, 0.0, 0.0)),
     "too fast"),
    ("zero rotation block", F.LHAND, F.after(M0 + 200, 1, M0 + 260), F.rotation_block("zero"), "not a rotation"),
    ("scaled rotation block", F.LHAND, F.after(M0 + 200, 1, M0 + 260), F.rotation_block("scaled"),
     "not a rotation"),
    ("sheared rotation block", F.PELVIS, F.after(M0 + 200, 1, M0 + 260), F.rotation_block("sheared"),
     "not a rotation"),
])
def test_implausible_poses_are_refused_counted_and_reported_once(tmp, clean, caplog, name, sensor, frames, change,
                                                                 reason):
    caplog.set_level(logging.WARNING)
    log = F.fault_log(tmp, name.replace(" ", "_"), frames, S[sensor], change)
    run = F.replay(log, engine())
    _sane(run)
    n = sum(frames(i) for i in range(F.KEEP_LINES))
    refused = run.summary["rejected_poses"]
    assert refused[reason][F.SHORT[sensor]] >= 1
    assert sum(by.get(F.SHORT[sensor], 0) for by in refused.values()) == n
    assert run.summary["device_losses"][F.SHORT[sensor]] >= 1
    assert sum("was refused" in r.getMessage() for r in caplog.records) == 1
    assert F.mean_deviation(run, clean) < 0.03


def test_nan_on_every_device_one_frame_in_seven(tmp, clean, caplog):
    caplog.set_level(logging.WARNING)
    log = F.fault_log(tmp, "nan_all", F.after(M0, 7), None, F.nan_pose)
    run = F.replay(log, engine())
    _sane(run)
    assert F.mean_deviation(run, clean) < 0.02  # (1.5 -> 13.4 cm of error before)
    assert run.summary["invalid_device_poses"] >= 6 * ((F.KEEP_LINES - M0) // 7)
    assert len(run.summary["flickering_devices"]) == 6  # and it is said


@pytest.mark.parametrize("name, edit_t", [
    ("one timestamp of 1e9 s", lambda i, t: 1e9 if i == M0 + 300 else t),
    ("a 5 s step back", lambda i, t: t - 5.0 if i >= M0 + 300 else t),
    ("a 30 s step forward", lambda i, t: t + 30.0 if i >= M0 + 300 else t),
])
def test_a_clock_that_jumps_is_resynced_with_one_warning_and_no_frame_lost(tmp, clean, caplog, name, edit_t):
    caplog.set_level(logging.WARNING)
    log = F.timestamp_log(tmp, name.replace(" ", "_"), edit_t)
    run = F.replay(log, engine())
    _sane(run)
    assert len(run.t) == len(clean.t)  # nothing dropped (a bad timestamp may lose < 10 %)
    assert np.all(np.diff(run.t) > 0)
    assert 1 <= run.summary["time_resyncs"] <= 2
    assert sum("clock jumps" in r.getMessage() for r in caplog.records) == 1
    assert F.max_deviation(run, clean) < 0.05


def test_real_time_replay_does_not_freeze_on_a_timestamp_far_in_the_future(tmp):
    log = F.timestamp_log(tmp, "t1e9_rt", lambda i, t: 1e9 if i == 400 else t)
    now = [0.0]

    def clock() -> float:  # a real-time replay on a clock that advances a frame per poll
        now[0] += 1 / 60
        return now[0]

    b = ReplayBackend(log, realtime=True, clock=clock)
    b.open()
    frames = []
    while (f := b.poll()) is not None and len(frames) < 5000:
        frames.append(f.t)
    assert b.ended and b.time_resyncs == 2  # it ended on time (frozen, it would poll for ever)
    assert len(frames) < 1.1 * F.KEEP_LINES
    after = frames[400:]
    assert len(set(after)) >= 0.75 * len(after)  # and kept moving after the jump, as before it


def test_a_damaged_gzip_ends_the_replay_cleanly_with_its_statistics(tmp, caplog):
    caplog.set_level(logging.WARNING)
    run = F.replay(F.damaged_gzip(tmp), engine())
    _sane(run)
    assert len(run.t) > 100 and "unreadable" in run.summary["read_error"]
    assert sum("cannot be read" in r.getMessage() for r in caplog.records) == 1


@pytest.mark.parametrize("swap, words", [((F.LFOOT, F.RFOOT), "two foot trackers look swapped"),
                                         ((F.PELVIS, F.LFOOT), "pelvis tracker and a foot tracker look swapped")])
def test_trackers_swapped_since_calibration_are_named_with_the_fix(tmp, caplog, swap, words):
    """The straps were swapped since the calibration: every frame is valid, the legs come out crossed."""
    a, b = S[swap[0]], S[swap[1]]
    tag = {a: b, b: a}

    def edit(i: int, obj: dict) -> dict:
        for d in obj["devices"]:
            d["serial"] = tag.get(d["serial"], d["serial"])
        return obj

    caplog.set_level(logging.WARNING)
    today = F.rewrite(tmp / f"swapped_{swap[1]}.jsonl.gz", edit)
    run = F.replay(today, engine(), calibrate_on=F.clean_log(tmp))
    assert words in run.summary["role_warning"] and "calibrate" in run.summary["role_warning"]
    assert sum(words in r.getMessage() for r in caplog.records) == 1


def test_no_role_warning_on_the_clean_walk(clean):
    assert "role_warning" not in clean.summary
    assert clean.summary["flickering_devices"] == [] and clean.summary["rejected_poses"] == {}
