"""The shift ensemble (tracker_daemon/engines/shift_ensemble.py): extrapolated phase windows, their
network input, the dual-quaternion blend, and what it does for the shipped model on real mocap."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tracker_daemon.engines import shift_ensemble as se
from tracker_daemon.kinematics import dualquat, quat
from tracker_daemon.kinematics.skeleton import SPARSE_JOINTS
from tracker_daemon.motion.resample import resample
from tracker_daemon.motion.retarget import load_canonical

DEFAULT = Path(__file__).resolve().parents[1] / "model" / "default"


def _constant_motion(T: int):
    """Six sensors at constant linear and angular velocity: (T+4, 6, 3), (T+4, 6, 4)."""
    rng = np.random.default_rng(0)
    t = np.arange(T + 4, dtype=float)[:, None, None]
    p0, v = rng.normal(size=(1, 6, 3)), 0.01 * rng.normal(size=(1, 6, 3))
    axis = rng.normal(size=(6, 3))
    q0 = quat.normalize(rng.normal(size=(6, 4)))
    turn = quat.from_axis_angle(axis, np.full(6, np.radians(2.0)))
    q = [q0]
    for _ in range(T + 3):
        q.append(quat.mul(turn, q[-1]))
    return p0 + t * v, np.stack(q)


def test_extrapolation_continues_a_constant_motion():
    pos, rot = _constant_motion(64)
    ep, eq = se.extrapolate(pos[:64], rot[:64], 3)
    np.testing.assert_allclose(ep, pos[64:67], atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(eq * rot[64:67], axis=-1)), 1.0, atol=1e-12)
    # a held sensor (tracking lost: its last pose repeated) stays held
    held_p, held_q = pos[:64].copy(), rot[:64].copy()
    held_p[-1], held_q[-1] = held_p[-2], held_q[-2]
    hp, hq = se.extrapolate(held_p, held_q, 2)
    np.testing.assert_allclose(hp, np.broadcast_to(held_p[-1], hp.shape), atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(hq * held_q[-1], axis=-1)), 1.0, atol=1e-12)


def test_phase_windows_put_the_current_frame_on_other_phases():
    pos, rot = _constant_motion(64)
    pw, rw = se.phase_windows(pos[:64], rot[:64], 3)
    assert pw.shape == (3, 64, 6, 3) and rw.shape == (3, 64, 6, 4)
    np.testing.assert_array_equal(pw[0], pos[:64])
    for k in range(3):
        np.testing.assert_array_equal(pw[k, : 64 - k], pos[k:64])  # past frames, shifted
        np.testing.assert_array_equal(pw[k, 63 - k], pos[63])  # the current frame at index 63-k
        np.testing.assert_allclose(pw[k], pos[k : 64 + k], atol=1e-12)  # the rest: the extrapolation
    with pytest.raises(ValueError, match="phases must be >= 1"):
        se.phase_windows(pos[:64], rot[:64], 0)
    with pytest.raises(ValueError, match="too many"):
        se.phase_windows(pos[:64], rot[:64], 33)


def test_phase_inputs_equal_the_training_preparation_of_each_window(walk_file):
    m = resample(load_canonical(walk_file), 60.0)
    pos, rot = m.world()
    sp, sr = pos[200:264, SPARSE_JOINTS], rot[200:264, SPARSE_JOINTS]
    for K in (1, 2, 3):
        q, d = se.phase_inputs(sp, sr, K)
        pw, rw = se.phase_windows(sp, sr, K)
        q2, d2 = dualquat.sparse_from_world(pw, rw)
        np.testing.assert_allclose(q[0], q2[0], atol=1e-12)  # window 0: the training's own, exactly
        # every window: the training's up to one sign per sensor, the anchor (the current frame) w >= 0
        sign = np.sign(np.sum(q[:, :, :, :4] * q2[:, :, :, :4], axis=-1))  # (K, W, S)
        assert np.all(sign == sign[:, :1])
        np.testing.assert_allclose(q, q2 * sign[..., None], atol=1e-12)
        np.testing.assert_allclose(d, d2, atol=1e-12)
        k = np.arange(K)
        assert np.all(q[k, sp.shape[0] - 1 - k, :, 0] >= 0)  # window k's current frame: index W-1-k


def test_the_sign_anchor_holds_through_the_boundary_until_the_band():
    """A sensor turning through 180 degrees from the root (w through 0, a wave) keeps its sign until w
    is SIGN_BAND past 0, then flips once; canonical signs flip at w = 0 (issue 13's elbow glitches)."""
    band = se.SIGN_BAND
    angles = np.radians(np.arange(150.0, 260.0, 0.5))
    real = quat.from_axis_angle(np.tile([[1.0, 0.0, 0.0]], (len(angles), 1)), angles)  # w = cos(a / 2)
    ref, held = None, []
    for r in real:
        s = se.anchor_signs(r[None], ref, band)[0]
        ref = (r * s)[None]
        held.append(s)
    held = np.array(held)
    w = real[:, 0]
    flips = np.flatnonzero(np.diff(held))
    assert len(flips) == 1 and w[flips[0] + 1] < -band <= w[flips[0]]  # once, at -band
    assert np.all(held[w >= -band] == 1.0)
    canonical = se.anchor_signs(real, None, band)
    np.testing.assert_array_equal(canonical, np.where(w < 0, -1.0, 1.0))  # no ref: w >= 0
    # and back: from the flipped side, the sign holds until w is band past 0 the other way
    back = se.anchor_signs(real[::-1], np.tile(ref, (len(real), 1)), band)
    np.testing.assert_array_equal(back, np.where(real[::-1, 0] < band, -1.0, 1.0))


def test_blend():
    rng = np.random.default_rng(1)
    rot = quat.normalize(rng.normal(size=(21, 4)))
    dq = dualquat.from_rot_trans(rot, rng.normal(size=(21, 3)))
    three = np.stack([dq, -dq, dq])  # the same poses, one with flipped signs
    got = se.blend(three)
    np.testing.assert_allclose(np.abs(np.sum(got[:, :4] * dq[:, :4], axis=-1)), 1.0, atol=1e-12)
    _, t = dualquat.to_rot_trans(got)
    np.testing.assert_allclose(t, dualquat.to_rot_trans(dq)[1], atol=1e-12)
    # two turns of +-10 degrees about one axis blend to no turn
    a = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.radians(10.0))
    mid = se.blend_rotations(np.stack([a, quat.conj(a)]))
    np.testing.assert_allclose(mid, quat.IDENTITY, atol=1e-12)


def test_ensemble_lowers_the_shipped_models_jitter_on_real_mocap(data_dir):
    """On validation clips, three phases against the paper's plain inference: less jerk, no
    worse positions (the numbers over the whole split are in model/default/report/). How much less
    depends on the model: the model of 12 Dec -14 % on the random split; style_v8, whose head network
    already steadies the pose, -2.6 % there and -2.2 % on these four clips (3.78 against 3.87)."""
    from model import evaluate as ev
    from model import metrics
    from model.inference import Reconstructor
    from model.split import split_files

    files = ev.pick_files(split_files(ev.list_bvh_files(data_dir))[1], 4)  # the random split's validation files
    recs = {k: Reconstructor.load(DEFAULT, phases=k) for k in (1, 3)}
    res: dict[int, list] = {1: [], 3: []}
    for f in files:
        mo = ev.load_eval_motion(f)
        sp, sr = ev.sparse_input(mo)
        for k, rec in recs.items():
            rot = quat.unroll(rec.reconstruct_sequence(sp, sr, mo.offsets), axis=0)
            res[k].append(metrics.evaluate_motion(rot, sp[:, 0], mo.rotations, mo.root_positions, mo.offsets, mo.fps))
    one, three = metrics.aggregate(res[1]), metrics.aggregate(res[3])
    print(f"\nphases 1: jitter {one['jitter']['mean']:.2f}, pos {one['pos_cm']['mean']:.3f} cm; "
          f"phases 3: jitter {three['jitter']['mean']:.2f}, pos {three['pos_cm']['mean']:.3f} cm")
    assert three["jitter"]["mean"] < 0.99 * one["jitter"]["mean"]
    assert three["pos_cm"]["mean"] <= one["pos_cm"]["mean"] * 1.02
