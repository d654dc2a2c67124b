"""The live OpenVR backend: the real failure on this machine (no SteamVR), and a fake IVRSystem
for connect, disconnect, invalid poses, button and quit events."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

try:
    import fake_openvr as fo  # tests/ is on sys.path (pytest's rootdir-less test modules)
except ImportError:  # tests is a package
    from tests import fake_openvr as fo
from tracker_daemon.app.cli import main
from tracker_daemon.app.record import record
from tracker_daemon.backends.openvr_backend import OpenVRBackend, SteamVRUnavailable
from tracker_daemon.backends.poselog import read_poselog


def test_real_openvr_init_fails_with_one_clear_line(capfd):
    import openvr  # pyopenvr, a runtime dependency: the real module, SteamVR absent

    b = OpenVRBackend(openvr_module=openvr)
    with pytest.raises(SteamVRUnavailable) as e:
        b.open()
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith("SteamVR is not running")
    assert "start SteamVR" in msg and "--log FILE" in msg
    assert "InitError" in msg  # says which OpenVR error it was
    out, err = capfd.readouterr()
    assert "VR Path Registry" not in err  # the C library's own noise is swallowed


def test_record_command_without_steamvr_prints_one_line(tmp_path, capsys):
    assert main(["record", "--out", str(tmp_path / "s.jsonl.gz"), "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("sparseposer-daemon record: error: SteamVR is not running")
    assert not (tmp_path / "s.jsonl.gz").exists()


def _mat(x: float) -> np.ndarray:
    return np.array([[1.0, 0, 0, x], [0, 1, 0, 1.6], [0, 0, 1, 0.2]])


def _setup() -> tuple[fo.FakeOpenVR, OpenVRBackend, list[float]]:
    vr = fo.FakeOpenVR()
    vr.connect(0, fo.FakeDevice("HMD", "LHR-HMD00001", matrix=_mat(0.0)), event=False)
    vr.connect(1, fo.FakeDevice("TrackingReference", "LHB-BASE0001"), event=False)
    vr.connect(3, fo.FakeDevice("Controller", "LHR-CTRL000L", role="LeftHand", matrix=_mat(0.3)), event=False)
    vr.connect(4, fo.FakeDevice("Controller", "LHR-CTRL000R", role="RightHand", matrix=_mat(-0.3)), event=False)
    vr.connect(6, fo.FakeDevice("GenericTracker", "LHR-TRK00001", matrix=_mat(0.1)), event=False)
    now = [0.0]
    b = OpenVRBackend(openvr_module=vr, clock=lambda: now[0], retry_initial_s=1.0, retry_max_s=4.0)
    return vr, b, now


def test_fake_devices_classes_roles_serials():
    vr, b, now = _setup()
    b.open()
    assert vr.init_calls == [fo.VRApplication_Background]
    f = b.poll()
    got = {d.index: (d.device_class, d.serial, d.role) for d in f.devices}
    assert got == {0: ("HMD", "LHR-HMD00001", None), 3: ("Controller", "LHR-CTRL000L", "LeftHand"),
                   4: ("Controller", "LHR-CTRL000R", "RightHand"), 6: ("GenericTracker", "LHR-TRK00001", None)}
    d3 = next(d for d in f.devices if d.index == 3)
    np.testing.assert_allclose(d3.matrix, _mat(0.3))
    assert d3.ok and d3.tracking_result == "Running_OK"
    b.close()
    assert vr.shutdowns == 1


def test_fake_connect_disconnect_and_invalid_pose():
    vr, b, now = _setup()
    b.open()
    assert len(b.poll().devices) == 4
    vr.connect(7, fo.FakeDevice("GenericTracker", "LHR-TRK00002", matrix=_mat(0.5)))
    f = b.poll()
    assert {d.serial for d in f.devices} >= {"LHR-TRK00002"}
    vr.disconnect(6)
    d6 = next(d for d in b.poll().devices if d.index == 6)
    assert not d6.connected and not d6.ok
    vr.devices[3].valid = False
    vr.devices[3].result = fo.TrackingResult_Running_OutOfRange
    vr.devices[4].matrix = np.full((3, 4), np.nan)
    f = b.poll()
    d3 = next(d for d in f.devices if d.index == 3)
    d4 = next(d for d in f.devices if d.index == 4)
    assert not d3.pose_valid and d3.tracking_result == "Running_OutOfRange"
    assert not d4.pose_valid and not d4.ok  # NaN from the driver counts as invalid
    vr.connect(6, vr.devices[6])  # back
    assert next(d for d in b.poll().devices if d.index == 6).ok


def test_fake_button_events():
    vr, b, now = _setup()
    b.open()
    vr.press(4)
    vr.press(4, pressed=False)
    vr.press(3, button=fo.k_EButton_Grip)
    ev = b.poll().events
    assert [(e.device_index, e.button, e.pressed) for e in ev] == [(4, "Trigger", True), (4, "Trigger", False), (3, "Grip", True)]
    assert b.poll().events == []


def test_fake_quit_acknowledges_and_reconnects_with_backoff():
    vr, b, now = _setup()
    b.open()
    assert len(b.poll().devices) == 4
    vr.quit()
    f = b.poll()  # never raises
    assert f.devices == [] and vr.acks == 1 and vr.shutdowns == 1 and not b.connected
    calls = len(vr.init_calls)
    for step in (0.5, 1.0, 2.0, 3.0, 5.0, 7.0):  # SteamVR still down: retries at 1, 3 (1+2), 7 (3+4) s
        now[0] = step
        assert b.poll().devices == []
    assert len(vr.init_calls) - calls == 3
    vr.running = True  # SteamVR restarted
    now[0] = 10.0
    assert b.poll().devices == []  # next retry is due at 11 s (backoff capped at 4 s)
    now[0] = 11.0
    f = b.poll()
    assert b.connected and b.reconnects == 1 and len(f.devices) == 4


def test_fake_ipc_failure_never_crashes():
    vr, b, now = _setup()
    b.open()
    vr.fail_ipc = True
    assert b.poll().devices == [] and not b.connected
    vr.fail_ipc = False
    now[0] = 1.0
    assert len(b.poll().devices) == 4


def test_fake_serial_not_yet_available_is_asked_again(caplog):
    """SteamVR answers TrackedProp_NotYetAvailable for a tracker's serial just after it connects: the backend
    asks again (at most every serial_retry_s) and, meanwhile, reports the device with no serial, never a
    made-up one that would stand for it for the rest of the session."""
    vr, b, now = _setup()
    vr.devices[6].serial_not_yet = 3
    b.open()
    with caplog.at_level(logging.INFO, logger="tracker_daemon.backends.openvr_backend"):
        asked = vr.system.serial_calls
        d6 = next(d for d in b.poll().devices if d.index == 6)
        assert d6.serial == "" and d6.ok  # there, tracked, with no identity
        assert vr.system.serial_calls - asked == 5  # all five devices asked once
        for t in (0.1, 0.2, 0.3, 0.4):  # not every 60 Hz poll
            now[0] = t
            assert next(d for d in b.poll().devices if d.index == 6).serial == ""
        assert vr.system.serial_calls - asked == 5
        for t in (0.5, 1.0):  # the second and third answers are still not yet
            now[0] = t
            assert next(d for d in b.poll().devices if d.index == 6).serial == ""
        assert vr.system.serial_calls - asked == 7
        now[0] = 1.5
        assert next(d for d in b.poll().devices if d.index == 6).serial == "LHR-TRK00001"
        now[0] = 5.0
        assert next(d for d in b.poll().devices if d.index == 6).serial == "LHR-TRK00001"
        assert vr.system.serial_calls - asked == 8  # known: not asked again
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warnings == ["device 6 has no serial yet (TrackedProp_NotYetAvailable); asking again until it has"]
    assert any(r.levelno == logging.INFO and "device 6 (GenericTracker) found its serial: LHR-TRK00001" in r.getMessage()
               for r in caplog.records)


def test_a_device_at_a_reused_index_gets_its_own_no_serial_warning(caplog):
    """The warning's once-key was cleared only when a serial came: a device that never got one, then another
    connected at its index without one either, was met in silence."""
    vr, b, now = _setup()
    vr.devices[6].serial_not_yet = 1000
    b.open()
    with caplog.at_level(logging.WARNING, logger="tracker_daemon.backends.openvr_backend"):
        b.poll()
        vr.disconnect(6)
        now[0] = 0.1
        b.poll()
        vr.connect(6, fo.FakeDevice("GenericTracker", "LHR-TRK00002", serial_not_yet=1000))
        now[0] = 0.2
        assert next(d for d in b.poll().devices if d.index == 6).serial == ""
    warnings = [r.getMessage() for r in caplog.records if "no serial yet" in r.getMessage()]
    assert len(warnings) == 2, warnings


def test_a_foot_tracker_whose_serial_comes_late_gets_its_role():
    """The reviewer's case: the left foot's serial is not yet available on the first read. Until it is,
    the calibration matches nothing to the foot; once it is, the foot is found and tracked."""
    from calibration.apply import ROLES
    from tracker_daemon.app.session import calibrate_from_stream
    from tracker_daemon.backends.replay import ReplayBackend

    walk = Path(__file__).resolve().parents[1] / "examples" / "walk.jsonl.gz"
    replay = ReplayBackend(walk, realtime=False)
    replay.open()
    calibration, _ = calibrate_from_stream(replay)
    replay.close()
    frame0 = read_poselog(walk).frames[0]
    vr = fo.FakeOpenVR()
    for d in frame0.devices:
        vr.connect(d.index, fo.FakeDevice(d.device_class, d.serial, role=d.role, matrix=d.matrix), event=False)
    foot = next(d.index for d in frame0.devices if d.serial == calibration.devices["LeftFoot"].serial)
    vr.devices[foot].serial_not_yet = 1
    now = [0.0]
    b = OpenVRBackend(openvr_module=vr, clock=lambda: now[0])
    b.open()
    k = ROLES.index("LeftFoot")
    valid = []
    for i in range(60):  # 1 s at 60 Hz
        now[0] = i / 60
        valid.append(bool(calibration.apply(b.poll()).valid[k]))
    assert valid == [False] * 30 + [True] * 30, valid  # asked again after 0.5 s, then found and used


def test_open_raises_with_fake_when_steamvr_is_down():
    vr = fo.FakeOpenVR(running=False)
    with pytest.raises(SteamVRUnavailable, match="InitError_Init_NoServerForBackgroundApp"):
        OpenVRBackend(openvr_module=vr).open()


def test_record_from_fake_steamvr(tmp_path):
    vr, b, now = _setup()
    b.open()
    vr.press(4)
    s = record(b, tmp_path / "live.jsonl.gz", rate_hz=200.0, max_frames=5)
    log = read_poselog(tmp_path / "live.jsonl.gz")
    assert s["frames"] == 5 and len(log.frames) == 5 and log.header["source"] == "openvr"
    assert log.frames[0].events[0].button == "Trigger"
    assert {d.serial for d in log.frames[-1].devices} == {"LHR-HMD00001", "LHR-CTRL000L", "LHR-CTRL000R", "LHR-TRK00001"}


def test_the_backends_stamp_frames_on_the_performance_counter():
    """Not ``time.monotonic``: on Windows before Python 3.13 it ticks every 15.6 ms, so a 60 Hz stream's
    frames would be stamped 15.6 and 31.3 ms apart (speeds and predictions off by up to half, a replay
    repeating and skipping frames). ``time.perf_counter`` is the pacer's clock too."""
    import time

    from tracker_daemon.backends.replay import ReplayBackend
    from tracker_daemon.outputs.vmc import VMCOutput
    from tracker_daemon.pacer import Pacer

    vr = fo.FakeOpenVR()
    assert OpenVRBackend(openvr_module=vr).clock is time.perf_counter
    assert ReplayBackend([]).clock is time.perf_counter
    assert Pacer(60.0).clock is time.perf_counter
    out = VMCOutput("127.0.0.1", 9)
    assert out.sender._clock is time.perf_counter  # (the send errors' re-arm timer)
    out.close()
