"""The reach step: tracked hands, feet and head land on their devices' joints; nothing else moves;
corrections ease in and out when a device stops or starts tracking."""
from __future__ import annotations

import numpy as np

from tracker_daemon.engines.reach import ReachStep
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.fk import forward_kinematics_frame
from tracker_daemon.kinematics.skeleton import (
    JOINT_INDEX,
    LIMB_CHAINS,
    N_JOINTS,
    REFERENCE_OFFSETS,
    SPARSE_JOINTS,
)

J = JOINT_INDEX
ROOT = np.array([0.0, 0.95, 0.0])


def _pose(seed: int) -> np.ndarray:
    """A plausible bent pose: every joint turned a little (up to ~25 degrees) from the T-pose."""
    rng = np.random.default_rng(seed)
    q = quat.from_rotvec(rng.normal(0.0, 0.25, (N_JOINTS, 3)))
    # elbows and knees well bent, so that targets near the hands and feet are within reach
    for j, v in ((J["LeftLowerArm"], [0.0, -1.0, 0.0]), (J["RightLowerArm"], [0.0, 1.0, 0.0]),
                 (J["LeftLowerLeg"], [1.0, 0.0, 0.0]), (J["RightLowerLeg"], [1.0, 0.0, 0.0])):
        q[j] = quat.normalize(quat.mul(q[j], quat.from_axis_angle(np.array(v), np.radians(60.0))))
    return q


def _targets(local: np.ndarray, nudge: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Where the devices put the sparse joints: the sparse joints of a nearby pose (every joint turned
    by a few degrees more, so the targets are reachable), a few cm from the network's."""
    rng = np.random.default_rng(seed)
    other = quat.normalize(quat.mul(quat.from_rotvec(rng.normal(0.0, nudge, (N_JOINTS, 3))), local))
    other[0] = local[0]
    pos, rot = forward_kinematics_frame(other, ROOT, REFERENCE_OFFSETS)
    return pos[SPARSE_JOINTS], rot[SPARSE_JOINTS]


def test_tracked_end_effectors_land_on_their_targets_in_position_and_rotation():
    for seed in range(5):
        net = _pose(seed)
        tp, tq = _targets(net, 0.08, seed + 100)
        out = ReachStep(REFERENCE_OFFSETS).apply(net, ROOT, tp, tq, np.ones(6, dtype=bool))
        pos, rot = forward_kinematics_frame(out, ROOT, REFERENCE_OFFSETS)
        for k, j in enumerate(SPARSE_JOINTS):
            if k == 0:
                continue
            tol = 0.005 if j == J["Head"] else 1e-6  # the spine's damped solve (target 0.5 cm); limbs are exact
            assert np.linalg.norm(pos[j] - tp[k]) < tol, (seed, j)
            assert np.degrees(quat.angle_between(rot[j], tq[k])) < 1e-4, (seed, j)
        np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-9)


def test_it_moves_only_the_limbs_of_tracking_devices():
    net = _pose(7)
    tp, tq = _targets(net, 0.1, 8)
    tracking = np.array([True, True, True, False, False, True])  # headset and left controller not tracking
    out = ReachStep(REFERENCE_OFFSETS, ease_frames=1).apply(net, ROOT, tp, tq, tracking)
    untouched = [J["Hips"], J["Spine"], J["Chest"], J["Neck"], J["Head"], J["LeftShoulder"],
                 *LIMB_CHAINS["left_arm"]]
    np.testing.assert_allclose(out[untouched], net[untouched])
    moved = [j for j in LIMB_CHAINS["right_arm"][1:]]
    assert np.all(np.degrees(quat.angle_between(out[moved], net[moved])) > 1e-3)


def test_a_device_that_stops_tracking_is_let_go_over_the_ease_frames_and_taken_back_as_smoothly():
    net = _pose(3)
    tp, tq = _targets(net, 0.1, 4)
    step = ReachStep(REFERENCE_OFFSETS, ease_frames=10)
    hand = J["RightHand"]
    tracking = np.ones(6, dtype=bool)
    positions = []
    for i in range(40):
        tracking[5] = not (10 <= i < 25)  # the right controller drops out for 15 frames
        out = step.apply(net, ROOT, tp, tq, tracking)
        positions.append(forward_kinematics_frame(out, ROOT, REFERENCE_OFFSETS)[0][hand])
    positions = np.array(positions)
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=-1)
    full = np.linalg.norm(positions[0] - forward_kinematics_frame(net, ROOT, REFERENCE_OFFSETS)[0][hand])
    assert full > 0.02  # a correction worth easing
    assert steps.max() < 0.25 * full  # spread over frames, never one jump
    assert np.linalg.norm(positions[9] - tp[5]) < 1e-6 and np.linalg.norm(positions[-1] - tp[5]) < 1e-6


def test_an_out_of_reach_target_is_approached_with_the_limb_straight():
    net = quat.identity((N_JOINTS,))
    tp, tq = _targets(net, 0.0, 1)
    tp[4] = tp[4] + np.array([0.5, 0.0, 0.0])  # half a metre beyond the outstretched left hand
    out = ReachStep(REFERENCE_OFFSETS).apply(net, ROOT, tp, tq, np.ones(6, dtype=bool))
    pos, _ = forward_kinematics_frame(out, ROOT, REFERENCE_OFFSETS)
    arm = pos[J["LeftHand"]] - pos[J["LeftUpperArm"]]
    reach = np.linalg.norm(REFERENCE_OFFSETS[J["LeftLowerArm"]]) + np.linalg.norm(REFERENCE_OFFSETS[J["LeftHand"]])
    assert abs(np.linalg.norm(arm) - reach) < 1e-6  # straight
    to_target = tp[4] - pos[J["LeftUpperArm"]]
    assert np.degrees(np.arccos(np.dot(arm, to_target) / np.linalg.norm(arm) / np.linalg.norm(to_target))) < 1e-3


def test_the_head_easing_out_keeps_the_tracked_hands_on_their_controllers():
    net = _pose(11)
    tp, tq = _targets(net, 0.1, 12)
    step = ReachStep(REFERENCE_OFFSETS, ease_frames=10)
    tracking = np.ones(6, dtype=bool)
    for i in range(6):
        tracking[3] = i >= 3  # the headset stops tracking for two frames, then is back: the spine eases
        out = step.apply(net, ROOT, tp, tq, tracking)
        pos, _ = forward_kinematics_frame(out, ROOT, REFERENCE_OFFSETS)
        for k, j in ((4, J["LeftHand"]), (5, J["RightHand"])):
            assert np.linalg.norm(pos[j] - tp[k]) < 1e-6, (i, j)


def _twist_deg(q: np.ndarray, bone: np.ndarray) -> float:
    axis = bone / np.linalg.norm(bone)
    half = np.arctan2(float(np.dot(q[1:], axis)), float(q[0]))
    return float(np.degrees(2 * half + (np.pi * 2 if half < -np.pi / 2 else 0) - (np.pi * 2 if half > np.pi / 2 else 0)))


def test_the_forearm_takes_its_share_of_the_hands_twist_and_the_hand_stays_on_its_controller():
    net = _pose(3)
    tp, tq = _targets(net, 0.05, 4)
    hand = J["LeftHand"]
    k = list(SPARSE_JOINTS).index(hand)
    # the controller rolled 80 degrees about the forearm: a wrist twisted that far would wrap
    pos0, rot0 = forward_kinematics_frame(net, ROOT, REFERENCE_OFFSETS)
    axis_world = quat.rotate(rot0[J["LeftLowerArm"]], REFERENCE_OFFSETS[hand])
    tq[k] = quat.normalize(quat.mul(quat.from_axis_angle(axis_world / np.linalg.norm(axis_world),
                                                         np.radians(80.0)), tq[k]))
    tracking = np.ones(6, dtype=bool)
    at_wrist = ReachStep(REFERENCE_OFFSETS, twist_share=0.0).apply(net, ROOT, tp, tq, tracking)
    shared = ReachStep(REFERENCE_OFFSETS).apply(net, ROOT, tp, tq, tracking)
    bone = REFERENCE_OFFSETS[hand]
    wrist_all = _twist_deg(at_wrist[hand], bone)
    assert abs(wrist_all) > 60.0  # the test's premise: most of the roll is at the wrist without sharing
    assert abs(_twist_deg(shared[hand], bone) - 0.5 * wrist_all) < 0.5
    # the forearm turned about its own axis by the other half
    turn = quat.mul(quat.conj(at_wrist[J["LeftLowerArm"]]), shared[J["LeftLowerArm"]])
    assert abs(_twist_deg(turn, bone) - 0.5 * wrist_all) < 0.5
    assert np.degrees(quat.angle(turn)) < 0.5 * abs(wrist_all) + 0.5  # a pure twist, no swing
    for out in (at_wrist, shared):
        pos, rot = forward_kinematics_frame(out, ROOT, REFERENCE_OFFSETS)
        assert np.linalg.norm(pos[hand] - tp[k]) < 1e-6
        assert np.degrees(quat.angle_between(rot[hand], tq[k])) < 1e-4
    pos_a, _ = forward_kinematics_frame(at_wrist, ROOT, REFERENCE_OFFSETS)
    pos_s, _ = forward_kinematics_frame(shared, ROOT, REFERENCE_OFFSETS)
    np.testing.assert_allclose(pos_s, pos_a, atol=1e-9)  # the elbow and every joint where they were


def test_apply_is_the_weights_update_then_the_solve():
    """The daemon keeps the easing (update) and hands the solve to an engine's graph when it has one."""
    net = _pose(9)
    tp, tq = _targets(net, 0.1, 10)
    a, b = ReachStep(REFERENCE_OFFSETS, ease_frames=4), ReachStep(REFERENCE_OFFSETS, ease_frames=4)
    tracking = np.ones(6, dtype=bool)
    for i in range(8):
        tracking[4] = not (2 <= i < 5)
        want = a.apply(net, ROOT, tp, tq, tracking)
        w = b.update(tracking)
        np.testing.assert_array_equal(w, a.weight)
        np.testing.assert_array_equal(b.solve(net, ROOT, tp, tq, w), want)
    assert b.solve(net, ROOT, tp, tq, np.zeros(6)) is net  # nothing to do: the network's pose itself
    assert a.settings() == {"legs": True, "head_passes": 3, "head_solve": "jacobi", "spine_share": [0.4, 0.3, 0.2],
                            "twist_share": 0.5, "shoulder_turn_deg": 20.0, "pole_mix": 0.05}


def test_the_forearm_never_turns_over_as_the_controller_rolls_through_a_half_turn():
    net = _pose(5)
    tp, tq0 = _targets(net, 0.05, 6)
    hand, lower = J["LeftHand"], J["LeftLowerArm"]
    k = list(SPARSE_JOINTS).index(hand)
    _, rot0 = forward_kinematics_frame(net, ROOT, REFERENCE_OFFSETS)
    axis = quat.rotate(rot0[J["LeftLowerArm"]], REFERENCE_OFFSETS[hand])
    axis /= np.linalg.norm(axis)
    prev = None
    for roll in np.arange(-300.0, 300.0, 1.0):  # through both half turns of the wrist's twist
        tq = tq0.copy()
        tq[k] = quat.normalize(quat.mul(quat.from_axis_angle(axis, np.radians(roll)), tq0[k]))
        out = ReachStep(REFERENCE_OFFSETS).apply(net, ROOT, tp, tq, np.ones(6, dtype=bool))
        if prev is not None:  # one degree of controller roll moves the forearm by about half a degree, never more
            assert np.degrees(quat.angle_between(out[lower], prev)) < 2.0, roll
        prev = out[lower]


def _arm_reach(hand: str) -> float:
    side = hand[: -len("Hand")]
    return float(np.linalg.norm(REFERENCE_OFFSETS[J[side + "LowerArm"]]) + np.linalg.norm(REFERENCE_OFFSETS[J[hand]]))


def _beyond_reach(net: np.ndarray, k: int, hand: str, beyond: float, direction: np.ndarray) -> np.ndarray:
    """A target ``beyond`` metres further than the arm reaches from its upper-arm joint, towards
    ``direction`` (the network's pose, left as it is: run with the headset not tracking, so that the
    spine and the shoulders on it stay where the network has them)."""
    pos, _ = forward_kinematics_frame(net, ROOT, REFERENCE_OFFSETS)
    side = hand[: -len("Hand")]
    return pos[J[side + "UpperArm"]] + (_arm_reach(hand) + beyond) * direction / np.linalg.norm(direction)


NO_HEAD = np.array([True, True, True, False, True, True])


def test_a_controller_just_out_of_the_arms_reach_turns_the_clavicle_and_the_hand_is_on_it():
    """The network holds the clavicles a little low: the controller is a few millimetres beyond the
    arm; the shoulder takes the rest, the hand lands on the controller in position and rotation. Further
    out the turn is held to its ramp (gentle, so the shoulder does not shake) and the hand gets most of
    the way."""
    net = _pose(2)
    tp, tq = _targets(net, 0.05, 3)
    for k, hand, side in ((4, "LeftHand", 1.0), (5, "RightHand", -1.0)):
        for beyond in (0.003, 0.008, 0.02):
            targets = tp.copy()
            targets[k] = _beyond_reach(net, k, hand, beyond, np.array([0.4 * side, 0.3, 0.8]))  # (across the clavicle)
            out = ReachStep(REFERENCE_OFFSETS, ease_frames=1).apply(net, ROOT, targets, tq, NO_HEAD)
            pos, rot = forward_kinematics_frame(out, ROOT, REFERENCE_OFFSETS)
            miss = np.linalg.norm(pos[J[hand]] - targets[k])
            if beyond < 0.01:
                assert miss < 1e-6, (hand, beyond)
            else:  # the arm straight: without the shoulder it would miss by all 2 cm
                assert miss < 0.35 * beyond, (hand, beyond, miss)
            assert np.degrees(quat.angle_between(rot[J[hand]], tq[k])) < 1e-4
            shoulder = J[hand[: -len("Hand")] + "Shoulder"]
            turned = np.degrees(quat.angle_between(out[shoulder], net[shoulder]))
            assert 0.0 < turned <= 20.0 + 1e-9, (hand, beyond, turned)
            other = J[("Right" if hand.startswith("Left") else "Left") + "Shoulder"]
            np.testing.assert_array_equal(out[other], net[other])  # its controller is within reach


def test_the_clavicle_turns_at_most_its_limit_and_the_arm_then_points_straight_at_the_target():
    net = _pose(4)
    tp, tq = _targets(net, 0.05, 5)
    tp[4] = _beyond_reach(net, 4, "LeftHand", 0.4, np.array([0.6, 0.6, 0.4]))
    out = ReachStep(REFERENCE_OFFSETS, ease_frames=1).apply(net, ROOT, tp, tq, NO_HEAD)
    turned = np.degrees(quat.angle_between(out[J["LeftShoulder"]], net[J["LeftShoulder"]]))
    assert abs(turned - 20.0) < 1e-6
    pos, _ = forward_kinematics_frame(out, ROOT, REFERENCE_OFFSETS)
    arm = pos[J["LeftHand"]] - pos[J["LeftUpperArm"]]
    assert abs(np.linalg.norm(arm) - _arm_reach("LeftHand")) < 1e-6
    to_target = tp[4] - pos[J["LeftUpperArm"]]
    assert np.degrees(quat.angle_between(quat.between(arm, to_target), quat.identity(()))) < 1e-3
    off = ReachStep(REFERENCE_OFFSETS, ease_frames=1, shoulder_turn_deg=0.0).apply(net, ROOT, tp, tq, NO_HEAD)
    np.testing.assert_array_equal(off[J["LeftShoulder"]], net[J["LeftShoulder"]])  # 0: never


def test_a_controller_moving_out_of_reach_and_back_moves_the_shoulder_and_hand_without_a_jump():
    net = _pose(6)
    tp, tq = _targets(net, 0.05, 7)
    shoulder, hand = J["RightShoulder"], J["RightHand"]
    prev_pos, prev_sh, turned = None, None, []
    for beyond in np.concatenate([np.linspace(-0.03, 0.06, 91), np.linspace(0.06, -0.03, 91)]):  # 1 mm a frame
        targets = tp.copy()
        targets[5] = _beyond_reach(net, 5, "RightHand", beyond, np.array([-0.5, -0.4, 0.5]))
        out = ReachStep(REFERENCE_OFFSETS, ease_frames=1).apply(net, ROOT, targets, tq, NO_HEAD)
        p = forward_kinematics_frame(out, ROOT, REFERENCE_OFFSETS)[0][hand]
        turned.append(np.degrees(quat.angle_between(out[shoulder], net[shoulder])))
        if prev_pos is not None:
            assert np.linalg.norm(p - prev_pos) < 0.0015  # the hand follows its 1 mm steps
            # the clavicle turns with the overshoot, never in one step: at most its ramp's 1.6 degrees per
            # millimetre (1.5 / a 5.3 cm clavicle), up to its 20 degrees
            assert np.degrees(quat.angle_between(out[shoulder], prev_sh)) < 2.0
        prev_pos, prev_sh = p, out[shoulder]
    turned = np.array(turned)
    assert turned[:30].max() == 0.0 and turned[-30:].max() == 0.0  # within reach: the network's own shoulder
    assert turned.max() > 10.0


def test_the_foot_turns_with_its_tracker_and_keeps_the_networks_bend_of_the_toes():
    net = _pose(8)
    tp, tq = _targets(net, 0.05, 9)
    for k, side in ((1, "Left"), (2, "Right")):
        turned = tq.copy()
        turned[k] = quat.normalize(quat.mul(quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.radians(20.0)), tq[k]))
        a = ReachStep(REFERENCE_OFFSETS).apply(net, ROOT, tp, tq, np.ones(6, dtype=bool))
        b = ReachStep(REFERENCE_OFFSETS).apply(net, ROOT, tp, turned, np.ones(6, dtype=bool))
        toes, foot = J[side + "Toes"], J[side + "Foot"]
        np.testing.assert_allclose(np.abs(np.sum(a[toes] * net[toes])), 1.0, atol=1e-9)  # the network's bend
        pa, ra = forward_kinematics_frame(a, ROOT, REFERENCE_OFFSETS)
        pb, rb = forward_kinematics_frame(b, ROOT, REFERENCE_OFFSETS)
        assert np.linalg.norm(pb[toes] - tp[k]) < 1e-6  # still on the tracker's joint
        assert abs(np.degrees(quat.angle_between(rb[foot], ra[foot])) - 20.0) < 1e-6  # the foot turned with it
