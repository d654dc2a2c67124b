"""The live path end to end: the OpenVR backend, on the fake of pyopenvr serving a recorded log frame by frame
as SteamVR would, drives the daemon (the shipped model) into a real localhost VMC receiver, scored against the
log's ground truth. On the way SteamVR quits and comes back, and a foot tracker is unplugged and plugged in
again: the body never stops, never leaves the user, and is as good as without the faults once they are over.
Needs only the bundled files (examples/, model/default/)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fake_openvr as fo  # noqa: E402
from osc_collector import OSCCollector  # noqa: E402
from test_e2e import vmc_world_positions  # noqa: E402

from tracker_daemon.app.session import calibrate_from_stream, make_engine  # noqa: E402
from tracker_daemon.backends.openvr_backend import OpenVRBackend  # noqa: E402
from tracker_daemon.backends.poselog import read_poselog  # noqa: E402
from tracker_daemon.backends.replay import ReplayBackend  # noqa: E402
from tracker_daemon.daemon import Daemon  # noqa: E402
from tracker_daemon.engines.smoothing import chain_smoothing  # noqa: E402
from tracker_daemon.outputs import make_output  # noqa: E402
from tracker_daemon.tools.ground_truth import load_ground_truth  # noqa: E402
from tracker_daemon.tracking.state import TrackingState  # noqa: E402

WALK = Path(__file__).resolve().parents[1] / "examples" / "walk.jsonl.gz"
QUIT_AT, RUNNING_AGAIN_AT = 600, 720  # frames: SteamVR quits at 10 s and is back at 12 s
UNPLUG_AT, PLUG_AT = 1100, 1250  # the left-foot tracker, 2.5 s
SETTLED = 1450  # faults over, fades done: from here the body is scored against the run without faults


def _live_run(faults: bool):
    log = read_poselog(WALK)
    replay = ReplayBackend(WALK, realtime=False)
    replay.open()
    calibration, _ = calibrate_from_stream(replay)  # the T-pose at the log's start (calibration is tested apart)
    replay.close()
    vr = fo.FakeOpenVR()
    for d in log.frames[0].devices:
        vr.connect(d.index, fo.FakeDevice(d.device_class, d.serial, role=d.role, matrix=d.matrix), event=False)
    foot = next(d.index for d in log.frames[0].devices if d.serial == calibration.devices["LeftFoot"].serial)
    now = [log.frames[0].t]
    backend = OpenVRBackend(openvr_module=vr, clock=lambda: now[0], retry_initial_s=1.0, retry_max_s=4.0)
    backend.open()
    engine = make_engine("onnx", None, 1, chain_smoothing(True))
    with OSCCollector() as rx:
        daemon = Daemon(backend, calibration, engine, [make_output("vmc", "127.0.0.1", rx.port)], paced=False)
        sent = 0
        for i, frame in enumerate(log.frames):
            if faults and i == QUIT_AT:
                vr.quit()
            if faults and i == RUNNING_AGAIN_AT:
                vr.running = True
            if faults and i == UNPLUG_AT:
                vr.disconnect(foot)
            if faults and i == PLUG_AT:
                vr.connect(foot, vr.devices[foot])
            now[0] = frame.t  # SteamVR's poses of this instant
            for d in frame.devices:
                dev = vr.devices[d.index]
                dev.matrix, dev.valid = d.matrix, d.pose_valid
            r = daemon.step()
            sent += r is not None and r.frame is not None
        daemon.close()
        packets = rx.wait_for(sent, timeout=10.0)
        assert not rx.errors
    return log, daemon, backend, packets


@pytest.fixture(scope="module")
def runs():
    return _live_run(faults=False), _live_run(faults=True)


def test_the_body_survives_steamvr_quitting_and_a_tracker_unplugged(runs):
    (log, _, _, clean), (_, daemon, backend, faulty) = runs
    n = len(log.frames)
    assert len(clean) == n and len(faulty) == n  # one frame on the wire every tick, through every fault
    assert backend.quits == 1 and backend.reconnects == 1
    gt = load_ground_truth(WALK)
    t0 = log.frames[0].t

    def gt_index(pkt) -> int:
        t = t0 + pkt.by_address()["/VMC/Ext/T"][0].args[0]
        return int(np.argmin(np.abs(gt.t - t)))

    pos = np.stack([vmc_world_positions(p) for p in faulty])
    assert np.isfinite(pos).all()
    # VMC's tracking flag: off while SteamVR is away, on again after
    ok = np.array([p.by_address()["/VMC/Ext/OK"][0].args[3] for p in faulty])
    assert ok[QUIT_AT + 30] == 0 and ok[UNPLUG_AT + 30] == 0 and ok[SETTLED:].all()
    # Never flung. While SteamVR was away the user walked on and the body stayed where it was last seen;
    # once back, it glides to the user in at most max_blend_frames (the resume fade), at a speed set by the
    # gap. Elsewhere no joint moves more in a frame than the truth's fastest motion and a few cm more.
    off = QUIT_AT + int(np.argmax(ok[QUIT_AT:] == 0))  # (after the hold time)
    back = off + int(np.argmax(ok[off:] == 1))
    fade = TrackingState().max_blend_frames
    gap = float(np.linalg.norm(pos[back - 1, 0] - gt.positions[gt_index(faulty[back - 1]), 0]))
    assert gap > 2.0  # metres walked while SteamVR was away: the case is the one meant
    step = np.linalg.norm(np.diff(pos, axis=0), axis=-1).max(axis=1)  # step[i]: frame i to i + 1
    truth = np.linalg.norm(np.diff(gt.positions, axis=0), axis=-1).max()
    gliding = np.zeros(len(step), dtype=bool)
    gliding[back - 1: back + fade] = True
    assert step[~gliding].max() < truth + 0.05, (step[~gliding].max(), truth)
    assert step[gliding].max() < truth + 1.5 * gap / fade + 0.01, (step[gliding].max(), gap)  # smoothstep: 1.5x
    hips_err = np.linalg.norm(pos[back + fade + 5, 0] - gt.positions[gt_index(faulty[back + fade + 5]), 0])
    assert hips_err < 0.1, hips_err  # with the user again after the fade
    # once over, as good as the run without faults (frame for frame, against the ground truth)
    err = {}
    for name, pk in (("clean", clean), ("faulty", faulty)):
        e = [np.linalg.norm(vmc_world_positions(p) - gt.positions[gt_index(p)], axis=-1).mean() for p in pk[SETTLED:]]
        err[name] = float(np.mean(e))
    assert err["faulty"] < err["clean"] + 0.002, err  # metres
    assert err["clean"] < 0.03, err
    assert daemon.tracking.losses.sum() >= 6  # all six with SteamVR away, then the foot
