"""The analytic IK baseline: reaches reachable targets, keeps bones, cm-level on real data."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from model import metrics
from tracker_daemon.engines import analytic_ik
from tracker_daemon.engines.analytic_ik import IKBaseline, two_bone_ik
from tracker_daemon.kinematics import fk, quat
from tracker_daemon.kinematics.skeleton import JOINT_INDEX as J
from tracker_daemon.kinematics.skeleton import PARENTS, REFERENCE_OFFSETS, SPARSE_JOINTS
from tracker_daemon.motion.resample import resample
from tracker_daemon.motion.retarget import load_canonical

REPO = __import__("pathlib").Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def motions(walk_file, wave_left_file):
    return [resample(load_canonical(f), 60) for f in (walk_file, wave_left_file)]


def _solve_motion(m, calibrate_toes=True):
    rot, root = analytic_ik.reconstruct(m, calibrate_toes=calibrate_toes)
    pos, grot = fk.forward_kinematics(rot, root, m.offsets, PARENTS)
    return rot, root, pos, grot


def test_two_bone_reaches_reachable_targets_exactly():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(500, 3))
    l1, l2 = 0.3, 0.25
    d = rng.uniform(0.06, 0.54, size=500)
    u = rng.normal(size=(500, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    t = a + d[:, None] * u
    pole = rng.normal(size=(500, 3))
    mid, u1, u2 = two_bone_ik(a, t, l1, l2, pole, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(np.linalg.norm(mid - a, axis=-1), l1, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(t - mid, axis=-1), l2, atol=1e-9)
    np.testing.assert_allclose(mid + l2 * u2, t, atol=1e-9)
    # The middle joint bends toward the pole side.
    side = np.sum((mid - a) * (pole - np.sum(pole * u, -1, keepdims=True) * u), axis=-1)
    assert (side > 0).mean() > 0.99


def test_out_of_reach_target_is_approached_straight():
    a = np.zeros(3)
    t = np.array([1.0, 0.0, 0.0])
    mid, u1, u2 = two_bone_ik(a, t, 0.3, 0.25, np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(u1, [1, 0, 0], atol=1e-4)
    np.testing.assert_allclose(u2, [1, 0, 0], atol=1e-4)


def test_reaches_sensors_on_real_data_within_reach(motions):
    for m in motions:
        rot, root, pos, grot = _solve_motion(m)
        gpos, grot_gt = m.world()
        for limb in analytic_ik.LIMBS:
            l1 = np.linalg.norm(m.offsets[limb.lower])
            l2 = np.linalg.norm(m.offsets[limb.end])
            tip = limb.tip
            # The IK's end joint target (the hand itself; the ankle implied by the toe sensor
            # with the toes at their calibrated rest rotation) against the IK's upper joint.
            target_end = gpos[:, limb.end]
            if tip != limb.end:
                foot_rot = quat.mul(grot_gt[:, tip], quat.conj(m.rotations[0, tip]))
                target_end = gpos[:, tip] - quat.rotate(foot_rot, np.broadcast_to(m.offsets[tip], gpos[:, tip].shape))
            dist = np.linalg.norm(target_end - pos[:, limb.upper], axis=-1)
            reach = (dist < l1 + l2 - 1e-3) & (dist > abs(l1 - l2) + 1e-3)
            assert reach.mean() > 0.5, limb.name
            err = 1000 * np.linalg.norm(pos[:, tip] - gpos[:, tip], axis=-1)
            assert err[reach].max() < 1.0, f"{limb.name}: {err[reach].max():.3f} mm"
        # Root, head and end-effector rotations are the sensors'.
        for j in (J["Hips"], J["Head"], J["LeftHand"], J["RightHand"], J["LeftToes"], J["RightToes"]):
            assert np.degrees(quat.angle_between(grot[:, j], grot_gt[:, j])).max() < 1e-4
        np.testing.assert_allclose(root, m.root_positions, atol=1e-12)


def test_keeps_bone_lengths_and_unit_rotations(motions):
    m = motions[0]
    rot, root, pos, _ = _solve_motion(m)
    np.testing.assert_allclose(np.linalg.norm(rot, axis=-1), 1.0, atol=1e-9)
    for j, p in enumerate(PARENTS):
        if p >= 0:
            np.testing.assert_allclose(np.linalg.norm(pos[:, j] - pos[:, p], axis=-1), np.linalg.norm(m.offsets[j]), atol=1e-9)


def test_cm_level_on_real_data(motions):
    for m in motions:
        rot, root, _, _ = _solve_motion(m)
        s = metrics.evaluate_motion(rot, root, m.rotations, m.root_positions, m.offsets, m.fps).summary()
        assert s["pos_cm"]["mean"] < 2.5, s
        assert s["ee_cm"]["mean"] < 1.0, s
        assert s["rot_deg"]["mean"] < 15.0, s
        assert s["root_cm"]["mean"] < 1e-9
        # head position from the spine solve
        _, _, pos, _ = _solve_motion(m)
        assert np.linalg.norm(pos[:, J["Head"]] - m.world()[0][:, J["Head"]], axis=-1).mean() < 0.01


def test_uncalibrated_toes_still_cm_level(motions):
    m = motions[0]
    rot, root, _, _ = _solve_motion(m, calibrate_toes=False)
    s = metrics.evaluate_motion(rot, root, m.rotations, m.root_positions, m.offsets, m.fps).summary()
    assert s["pos_cm"]["mean"] < 4.0 and s["ee_cm"]["mean"] < 3.0, s


def test_pole_heuristics_knees_forward_elbows_down():
    ik = IKBaseline(REFERENCE_OFFSETS)
    world = np.zeros((21, 3))
    for j, p in enumerate(PARENTS):
        if p >= 0:
            world[j] = world[p] + REFERENCE_OFFSETS[j]
    world += [0.0, 0.95, 0.0]
    sp = world[SPARSE_JOINTS].copy()
    sr = quat.identity((6,))
    sp[1:3, 1] += 0.25  # both feet lifted: knees must bend
    sp[4] = world[J["LeftUpperArm"]] + [0.05, -0.1, 0.25]  # hands in front of the chest
    sp[5] = world[J["RightUpperArm"]] + [-0.05, -0.1, 0.25]
    rot, root = ik.solve(sp, sr)
    pos, _ = fk.forward_kinematics(rot, root, REFERENCE_OFFSETS, PARENTS)
    for up, lo, end in (("LeftUpperLeg", "LeftLowerLeg", "LeftFoot"), ("RightUpperLeg", "RightLowerLeg", "RightFoot")):
        assert pos[J[lo], 2] > max(pos[J[up], 2], pos[J[end], 2]) + 0.05  # knee forward (+Z)
    for up, lo, hand in (("LeftUpperArm", "LeftLowerArm", "LeftHand"), ("RightUpperArm", "RightLowerArm", "RightHand")):
        mid_line = 0.5 * (pos[J[up]] + pos[J[hand]])
        assert pos[J[lo], 1] < mid_line[1] - 0.03  # elbow below the shoulder-hand line
        assert pos[J[lo], 2] < mid_line[2]  # and behind it
    np.testing.assert_allclose(pos[SPARSE_JOINTS[4:]], sp[4:], atol=1e-9)


def test_single_frame_matches_batch(motions):
    m = motions[1]
    gpos, grot = m.world()
    sp, sr = gpos[:, SPARSE_JOINTS], grot[:, SPARSE_JOINTS]
    ik = IKBaseline(m.offsets)
    batch, _ = ik.solve(sp[:20], sr[:20])
    one, root = ik.solve(sp[7], sr[7])
    assert one.shape == (21, 4) and root.shape == (3,)
    np.testing.assert_allclose(one, batch[7], atol=1e-12)


def test_runtime_module_never_imports_torch():
    code = "import sys, tracker_daemon.engines.analytic_ik, model.metrics; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_frame_solver_is_the_vectorised_solve(motions):
    """The IK engine's per-tick solver (plain floats, analytic_ik_frame.FrameIK) computes what the
    vectorised solve computes, on every frame of real mocap, calibrated toes or not, with other settings."""
    from tracker_daemon.engines.analytic_ik import IKBaselineConfig
    from tracker_daemon.engines.analytic_ik_frame import FrameIK

    configs = [None, IKBaselineConfig(spine_weights=(0.2, 0.5, 0.3), spine_passes=3, elbow_out=0.0,
                                      knee_foot_weight=0.8)]
    for m in motions:
        gpos, grot = m.world()
        sp, sr = gpos[:, SPARSE_JOINTS], grot[:, SPARSE_JOINTS]
        for toes, config in ((m.rotations[0, [J["LeftToes"], J["RightToes"]]], None), (None, configs[1])):
            ik = IKBaseline(m.offsets, config, toes)
            want, want_root = ik.solve(sp, sr)
            frame = FrameIK(ik)
            for t in range(len(sp)):
                got, root = frame.solve(sp[t], sr[t])
                assert np.abs(got - want[t]).max() < 1e-9, t
                np.testing.assert_array_equal(root, want_root[t])
    # sensors out of reach and a straight limb: the arms' targets far away, the feet right under the hips
    ik = IKBaseline(REFERENCE_OFFSETS)
    sp, sr = np.zeros((6, 3)), quat.identity((6,))
    sp[0], sp[3] = [0.0, 0.95, 0.0], [0.0, 1.6, 0.05]
    sp[1], sp[2] = [0.1, 0.95, 0.1], [-0.1, 0.0, 0.1]
    sp[4], sp[5] = [3.0, 1.4, 0.0], [-0.3, 1.4, 0.0]
    np.testing.assert_allclose(FrameIK(ik).solve(sp, sr)[0], ik.solve(sp, sr)[0], atol=1e-9)


def test_ik_engine_solves_the_windows_last_frame(motions):
    from tracker_daemon.engines.ik_engine import IKPoseEngine
    from tracker_daemon.kinematics.skeleton import JOINT_INDEX, TPOSE_LOCAL

    m = motions[0]
    gpos, grot = m.world()
    sp, sr = gpos[:, SPARSE_JOINTS], grot[:, SPARSE_JOINTS]
    eng = IKPoseEngine(m.offsets)
    # the engine's toes rest: the calibration T-pose's flat foot
    toes_rest = TPOSE_LOCAL[[JOINT_INDEX["LeftToes"], JOINT_INDEX["RightToes"]]]
    want, _ = IKBaseline(m.offsets, None, toes_rest).solve(sp, sr)
    prev = None
    for t in range(64, 64 + 40):
        local = eng.infer(sp[t - 64 : t], sr[t - 64 : t])
        w = quat.align_hemisphere(quat.normalize(want[t - 1]), prev)
        np.testing.assert_allclose(local, w, atol=1e-9)
        prev = local
    assert eng.last_ms > 0.0  # the solve alone is timed, for the bench
