"""The tracking stage: the 64-frame ring buffer and the per-device loss policy."""
from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from tracker_daemon.kinematics import quat  # noqa: E402
from tracker_daemon.tracking.ring_buffer import SparseRingBuffer  # noqa: E402
from tracker_daemon.tracking.state import TrackingState  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
WALK = REPO / "examples" / "walk.jsonl.gz"



# --------------------------------------------------------------------------- ring buffer


def _frame(v: float):
    return np.full((6, 3), v), quat.normalize(np.tile([1.0, v, 0.0, 0.0], (6, 1)))


def test_ring_buffer_fills_with_the_first_frame_then_rolls():
    rb = SparseRingBuffer(4)
    with pytest.raises(ValueError):
        rb.window()
    rb.push(*_frame(1.0))
    p, _ = rb.window()
    assert p.shape == (4, 6, 3) and np.all(p == 1.0)  # repeated at start
    for v in (2.0, 3.0, 4.0, 5.0, 6.0):
        rb.push(*_frame(v))
    p, r = rb.window()
    assert list(p[:, 0, 0]) == [3.0, 4.0, 5.0, 6.0]  # oldest first, current last
    assert np.allclose(r[-1], _frame(6.0)[1])
    assert np.shares_memory(p, rb._pos)  # a view, no copy per tick
    rb.reset()
    rb.push(*_frame(9.0))
    assert np.all(rb.window()[0] == 9.0)


def test_ring_buffer_every_offset_matches_a_plain_history():
    rb = SparseRingBuffer(64)
    hist = []
    rng = np.random.default_rng(0)
    for t in range(200):
        f = (rng.normal(size=(6, 3)), quat.normalize(rng.normal(size=(6, 4))))
        rb.push(*f)
        hist.append(f[0])
        want = np.stack(([hist[0]] * 64 + hist)[-64:])
        assert np.array_equal(rb.window()[0], want)


# --------------------------------------------------------------------------- scheduling
def _tpose_sparse():
    pos = np.array([[0, 1, 0], [0.1, 0.05, 0.1], [-0.1, 0.05, 0.1], [0, 1.6, 0], [0.8, 1.4, 0], [-0.8, 1.4, 0]], float)
    rot = quat.identity((6,))
    return pos, rot


def test_tracking_hold_then_follow_then_announce_once_then_resume_smoothly(caplog):
    ts = TrackingState(hold_s=0.5, blend_frames=10)
    pos, rot = _tpose_sparse()
    dt = 1 / 60
    ok = np.ones(6, dtype=bool)
    for i in range(10):
        ts.update(i * dt, pos, rot, ok)
    # the left controller (index 4) is lost; the body walks +z at 1 m/s for 2 s
    caplog.set_level(logging.INFO, logger="tracker_daemon.tracking.state")
    held = pos[4].copy()
    fed_hist = []
    for i in range(120):
        p = pos.copy()
        p[[0, 1, 2, 3, 5], 2] += (i + 1) * dt
        p[4] = np.nan  # the calibration measures nothing for it
        st = ok.copy()
        st[4] = False
        age = (i + 1) * dt
        fp, fq = ts.update((9 + i + 1) * dt, p, rot, st)
        fed_hist.append(fp[4].copy())
        if age < 0.5 - 1e-9:
            assert ts.states[4] == "held"
            if age <= ts.predict_s:
                assert np.allclose(fp[4], held)  # its last motion (none) carried on: frozen, as trained
            # (then it starts riding with the pelvis, faded in: the step bound below holds throughout)
        else:
            assert ts.states[4] == "lost"
        if age > 1.6:
            # rides with the pelvis where it was relative to it: beside the body, not left behind
            assert np.allclose(fp[4] - p[0], pos[4] - pos[0], atol=1e-6)
    steps = np.linalg.norm(np.diff(np.array(fed_hist), axis=0), axis=-1)
    assert steps.max() < 0.021 + dt  # faded in: at most 2 cm per frame on top of the body's own motion
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("lost tracking" in m for m in msgs) == 1  # said once
    assert "left controller" in msgs[0]
    # it comes back, somewhere else: fed position moves there without a jump
    back = p.copy()
    back[4] = p[0] + np.array([0.5, 0.3, 0.2])
    steps = []
    prev = fed_hist[-1]
    for i in range(80):
        fp, _ = ts.update((130 + i) * dt, back, rot, ok)
        steps.append(np.linalg.norm(fp[4] - prev))
        prev = fp[4].copy()
    assert max(steps) < 0.021 + 1e-9  # the fade adds at most 2 cm per frame
    assert np.allclose(fp[4], back[4]) and ts.states[4] == "ok"
    assert any("tracking again" in r.getMessage() for r in caplog.records)
    assert ts.losses[4] == 1


def test_tracking_missing_device_is_announced_once_and_sits_at_its_tpose_place(caplog):
    pos, rot = _tpose_sparse()
    ts = TrackingState(rest_positions=pos, rest_rotations=rot)
    caplog.set_level(logging.WARNING, logger="tracker_daemon.tracking.state")
    st = np.ones(6, dtype=bool)
    st[2] = False
    for i in range(30):
        p = pos + np.array([0.0, 0.0, 0.1 * i])
        p[2] = np.nan
        fp, _ = ts.update(i / 60, p, rot, st)
    assert np.allclose(fp[2], pos[2] + [0, 0, 2.9])  # its T-pose place relative to the pelvis
    assert sum("not found" in r.getMessage() for r in caplog.records) == 1
    assert ts.states[2] == "missing"


def test_tracking_hold_policy_keeps_the_world_pose():
    pos, rot = _tpose_sparse()
    ts = TrackingState(policy="hold")
    ts.update(0.0, pos, rot, np.ones(6, dtype=bool))
    p = pos + [0, 0, 1.0]
    p[5] = np.nan
    st = np.array([True] * 5 + [False])
    fp, _ = ts.update(2.0, p, rot, st)
    assert np.allclose(fp[5], pos[5])
    with pytest.raises(ValueError):
        TrackingState(policy="explode")


def test_imu_only_tracking_counts_as_lost():
    """SteamVR keeps pose_valid on an occluded tracker (Running_OutOfRange) while its
    position drifts on the IMU: the daemon must treat it as lost, like a dropped pose."""
    from tracker_daemon.backends.base import DeviceSample

    m = np.hstack([np.eye(3), np.zeros((3, 1))])
    ok = DeviceSample(3, "GenericTracker", "LHR-1", None, m, pose_valid=True)
    assert ok.ok
    for result in ("Running_OutOfRange", "Fallback_RotationOnly", "Uninitialized"):
        assert not DeviceSample(3, "GenericTracker", "LHR-1", None, m, pose_valid=True, tracking_result=result).ok


def test_a_lost_device_holds_its_last_good_pose_and_a_never_seen_one_its_tpose_place():
    """The calibration only measures (NaN where a device is not valid); holding is the tracking
    state's: the last believed pose, on the hemisphere of the one before, never NaN."""
    pos, rot = _tpose_sparse()
    rest = pos + [0.0, 0.0, 5.0]
    ts = TrackingState(rest_positions=rest, rest_rotations=rot)
    valid = np.array([True, True, False, True, True, True])
    p = pos.copy()
    p[2] = np.nan
    fp, fq = ts.update(0.0, p, rot, valid)
    assert np.all(np.isfinite(fp)) and np.all(np.isfinite(fq))
    # its calibrated T-pose place relative to the pelvis (the T-pose stood 5 m away)
    assert np.allclose(fp[2], pos[2]) and ts.states[2] == "missing"
    # one good frame with a flipped quaternion (same rotation): kept on the previous hemisphere
    q = rot.copy()
    q[4] = -q[4]
    fp, fq = ts.update(1 / 60, pos, q, np.ones(6, dtype=bool))
    assert fq[4, 0] > 0
    # then the right controller is lost: its last good pose is held while the body moves on
    p = pos + [0.0, 0.0, 0.01]
    p[5] = np.nan
    fp, _ = ts.update(2 / 60, p, rot, np.array([True] * 5 + [False]))
    assert np.allclose(fp[5], pos[5]) and ts.states[5] == "held"


def test_the_gate_refuses_non_finite_poses_that_claim_to_be_valid():
    pos, rot = _tpose_sparse()
    ts = TrackingState()
    ts.update(0.0, pos, rot, np.ones(6, dtype=bool))
    p, q = pos.copy(), rot.copy()
    p[0, 1] = np.inf
    q[3] = np.nan
    fp, fq = ts.update(1 / 60, p, q, np.ones(6, dtype=bool))  # "valid", but not believable
    assert np.all(np.isfinite(fp)) and np.all(np.isfinite(fq))
    assert np.allclose(fp[0], pos[0]) and np.allclose(fq[3], rot[3])
    assert ts.states[0] == "held" and ts.states[3] == "held"
    assert list(ts.rejected) == [1, 0, 0, 1, 0, 0]


def test_absurd_device_matrices_are_refused_without_numpy_warnings():
    # A pose log or driver may hand any finite number: 1e308 overflows in the tests' products. The pose is
    # refused as not a rotation and counted; numpy's own RuntimeWarnings must not reach the user's terminal.
    import warnings

    from tracker_daemon.tracking.gate import NOT_A_ROTATION

    pos, rot = _tpose_sparse()
    ts = TrackingState()
    ts.update(0.0, pos, rot, np.ones(6, dtype=bool), np.tile(np.eye(3), (6, 1, 1)))
    dev = np.tile(np.eye(3), (6, 1, 1))
    dev[2] = 1e308
    p = pos.copy()
    p[4] = [1e308, 1e308, 1e308]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fp, _ = ts.update(1 / 60, p, rot, np.ones(6, dtype=bool), dev)
    assert np.allclose(fp[[2, 4]], pos[[2, 4]])  # held where they were
    assert ts.gate.refused[NOT_A_ROTATION][2] == 1 and list(ts.rejected) == [0, 0, 1, 0, 1, 0]


def test_steady_low_passes_only_the_limbs_of_sensors_not_tracking():
    from tracker_daemon.kinematics.skeleton import JOINT_INDEX, LIMB_CHAINS, N_JOINTS

    pos, rot = _tpose_sparse()
    ts = TrackingState(lost_smoothing=0.25)
    valid = np.array([True, True, True, True, False, True])  # the left controller is not tracking
    p = pos.copy()
    p[4] = np.nan
    ts.update(0.0, pos, rot, np.ones(6, dtype=bool))
    ts.update(1 / 60, p, rot, valid)
    last = quat.identity((N_JOINTS,))
    new = quat.normalize(np.tile([0.0, 0.0, 1.0, 0.0], (N_JOINTS, 1)) + last)  # 90 degrees about y
    out = ts.steady(new, last)
    arm = list(LIMB_CHAINS["left_arm"])
    others = [j for j in range(N_JOINTS) if j not in arm]
    np.testing.assert_allclose(out[others], new[others])
    ang = np.degrees(quat.angle_between(out[arm], last[arm]))
    np.testing.assert_allclose(ang, 0.25 * 90.0, atol=1e-6)
    assert ts.steady(new, None) is new
    assert JOINT_INDEX["LeftHand"] in arm


def test_a_held_device_riding_with_its_anchor_does_not_jump_when_the_anchor_drops_a_frame():
    pos, rot = _tpose_sparse()
    ts = TrackingState()
    dt = 1 / 60
    ok = np.ones(6, dtype=bool)
    ts.update(0.0, pos, rot, ok)
    fed = []
    for i in range(1, 30):  # walking at 1.5 m/s; the left controller lost from frame 1 on
        p = pos + np.array([0.0, 0.0, 1.5 * i * dt])
        p[4] = np.nan
        v = ok.copy()
        v[4] = False
        v[0] = i != 15  # the pelvis (the controller's anchor) drops one frame while it rides along
        if not v[0]:
            p[0] = np.nan
        fp, _ = ts.update(i * dt, p, rot, v)
        fed.append(fp[4].copy())
    steps = np.linalg.norm(np.diff(np.array(fed), axis=0), axis=-1)
    assert steps.max() < 0.021 + 1.5 * dt + 1e-9  # never more than the fade's 2 cm on top of the walk


def test_policy_freeze_does_not_freeze_on_a_device_that_was_never_there():
    pos, rot = _tpose_sparse()
    ts = TrackingState(policy="freeze", rest_positions=pos, rest_rotations=rot)
    v = np.array([True, True, False, True, True, True])
    p = pos.copy()
    p[2] = np.nan
    for i in range(5):
        ts.update(i / 60, p, rot, v)
    assert ts.states[2] == "missing" and not ts.freeze_output


def test_the_gate_believes_a_moved_tracking_space_again_each_time():
    from tracker_daemon.tracking.gate import GateLimits, PlausibilityGate

    g = PlausibilityGate(GateLimits())
    pos, rot = _tpose_sparse()
    t, shift = 0.0, np.zeros(3)
    g.check(t, pos, rot, np.ones(6, dtype=bool))
    for jump in (10.0, -10.0):  # SteamVR re-centres the space twice
        shift = shift + [jump, 0.0, 0.0]
        frames = 0
        while True:
            t += 1 / 60
            frames += 1
            ok = g.check(t, pos + shift, rot, np.ones(6, dtype=bool))
            if ok.all():
                break
            assert frames < 100
        assert frames <= int(g.limits.resync_s * 60) + 2, (jump, frames)


def test_a_glitching_headset_does_not_take_the_body_devices_down_with_it():
    from tracker_daemon.tracking.gate import GateLimits, PlausibilityGate

    g = PlausibilityGate(GateLimits())
    pos, rot = _tpose_sparse()
    g.check(0.0, pos, rot, np.ones(6, dtype=bool))
    p = pos.copy()
    p[3] += [3.0, 0.0, 0.0]  # one frame of a headset 3 m off
    ok = g.check(1 / 60, p, rot, np.ones(6, dtype=bool))
    assert list(ok) == [True, True, True, False, True, True]


def _dash_with_a_pelvis_loss(ts: TrackingState, lost=range(30, 38), frames: int = 60):
    """The body runs +z at 5 m/s and stops dead while the pelvis tracker (index 0) is lost:
    per frame, the fed pelvis and the true one."""
    pos, rot = _tpose_sparse()
    dt = 1 / 60
    z, fed, truth = 0.0, [], []
    for i in range(frames):
        if i < 33:
            z += 5.0 * dt
        p = pos.copy()
        p[:, 2] += z
        ok = np.ones(6, dtype=bool)
        if i in lost:
            ok[0] = False
            p[0] = np.nan
        fp, _ = ts.update(i * dt, p, rot, ok)
        fed.append(fp[0].copy())
        truth.append(pos[0] + [0.0, 0.0, z])
    return np.array(fed), np.array(truth)


def test_a_lost_pelvis_rides_with_the_headset_from_its_first_lost_frame():
    # (issue 13: carried on at its last velocity, a pelvis lost as the user stops from a dash ran on
    # 40-60 cm past the body, and the body went with it)
    fed, truth = _dash_with_a_pelvis_loss(TrackingState())
    err = np.linalg.norm(fed - truth, axis=1)
    assert err[30:38].max() < 1e-6  # the headset moved as the pelvis did: exactly where it is
    old, truth = _dash_with_a_pelvis_loss(TrackingState(hips_follow_head=False))
    assert np.linalg.norm(old - truth, axis=1)[30:38].max() > 0.15  # the prediction of before ran on (17 cm)


def _walk(ts: TrackingState, pelvis_lost: range, head_lost: range = range(0), back_offset: float = 0.0):
    """The user walks +z at 2 m/s for 60 frames; the pelvis (and maybe the headset) drop out: per frame the
    fed pelvis, the pelvis the tracker reports (``back_offset`` m off in x once it is back) and the headset."""
    pos, rot = _tpose_sparse()
    dt = 1 / 60
    fed = []
    for i in range(60):
        p = pos.copy()
        p[:, 2] += 2.0 * dt * i
        ok = np.ones(6, dtype=bool)
        if i in pelvis_lost:
            ok[0] = False
            p[0] = np.nan
        elif i > pelvis_lost.start:
            p[0, 0] += back_offset
        if i in head_lost:
            ok[3] = False
            p[3] = np.nan
        fp, _ = ts.update(i * dt, p, rot, ok)
        fed.append((fp[0].copy(), p[0].copy(), p[3].copy()))
    return fed


def test_a_returning_device_fades_from_where_its_ride_has_it_now():
    # the pelvis rides with the headset, which walks on; the pelvis tracker comes back 6 cm from the ride
    fed = _walk(TrackingState(), range(20, 30), back_offset=0.06)
    ride = fed[29][0] - fed[29][2]  # the pelvis relative to the headset while it rode
    at_return = fed[30][0] - (fed[30][2] + ride)
    assert np.linalg.norm(at_return) < 0.021  # from the ride's pose now, a fade step (not a frame of walking behind)
    off = [np.linalg.norm(f - t) for f, t, _ in fed[30:]]
    assert all(b <= a + 1e-9 for a, b in zip(off, off[1:])) and off[-1] < 1e-6  # faded out, never back up


@pytest.mark.parametrize("head_lost", [range(25, 30), range(22, 28)])
def test_a_riding_pelvis_whose_headset_drops_out_is_faded_back_onto_it(head_lost):
    # the pelvis is lost for frames 20-39 while the user walks at 2 m/s; the headset, its anchor, drops out
    # for a few frames in between: the pelvis stays put meanwhile, and rides with it again, faded in, when it is back
    fed = _walk(TrackingState(), range(20, 40), head_lost)
    steps = np.linalg.norm(np.diff(np.array([f for f, _, _ in fed]), axis=0), axis=1)
    assert steps.max() < 2.0 / 60 + 0.021 + 1e-9  # the walk's own step plus at most a fade step: no jump


def test_steady_pulls_each_sensors_joints_by_its_own_weight_as_one_slerp_each_would():
    # several sensors steadied at once, each at its own weight: the same floats as one slerp per sensor
    from tracker_daemon.kinematics.skeleton import N_JOINTS
    from tracker_daemon.tracking.state import _STEADIED

    pos, rot = _tpose_sparse()
    ts = TrackingState(lost_smoothing=0.25)
    ts.update(0.0, pos, rot, np.ones(6, dtype=bool))
    rng = np.random.default_rng(5)
    last = quat.normalize(rng.normal(size=(N_JOINTS, 4)))
    new = quat.normalize(rng.normal(size=(N_JOINTS, 4)))
    lost = np.array([True, False, True, True, False, True])  # pelvis, left foot, head, right hand tracking
    for frame in range(1, 12):  # lost for 5 frames, then back: weights lost_smoothing, then releasing
        valid = lost if frame < 6 else np.ones(6, dtype=bool)
        p = pos.copy()
        p[~valid] = np.nan
        ts.update(frame / 60, p, rot, valid)
        w_before = ts._steady_w.copy()
        out = ts.steady(new, last)
        w = ts._steady_w
        assert frame < 6 or not np.array_equal(w, w_before) or w.min() >= 1.0
        want = new.copy()
        for k in np.flatnonzero(w < 1.0):
            idx = _STEADIED[k]
            want[idx] = quat.slerp(last[idx], new[idx], np.full(len(idx), w[k]))
        np.testing.assert_array_equal(out, want)
        if frame < 6:
            assert (w < 1.0).sum() == 2
