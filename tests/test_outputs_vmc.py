"""The VMC protocol output on the wire (real localhost UDP, decoded by python-osc)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from osc_collector import OSCCollector  # noqa: E402
from output_frames import (  # noqa: E402
    F32,
    M,
    S,
    left_arm_raised_frame,
    make_frame,
    unity_fk,
    unity_matrix,
    vmc_pose,
)

from tracker_daemon.kinematics import quat  # noqa: E402
from tracker_daemon.kinematics.skeleton import (  # noqa: E402
    JOINT_INDEX,
    JOINT_NAMES,
    REFERENCE_OFFSETS,
)
from tracker_daemon.motion.retarget import load_canonical  # noqa: E402
from tracker_daemon.outputs import make_output  # noqa: E402
from tracker_daemon.outputs.base import BodyFrame  # noqa: E402
from tracker_daemon.outputs.unity import to_unity_position  # noqa: E402
from tracker_daemon.outputs.vmc import VMCOutput  # noqa: E402
from tracker_daemon.outputs.vmc_pose import standing_hips_height  # noqa: E402


@pytest.fixture
def rx():
    c = OSCCollector()
    yield c
    c.close()


def test_vmc_bundle_per_frame_addresses_and_types(rx):
    out = make_output("vmc", "127.0.0.1", rx.port)
    assert isinstance(out, VMCOutput)
    for k in range(5):
        out.send(make_frame(t=1000.0 + k / 60))
    pkts = rx.wait_for(5)
    assert len(rx.settle()) == 5 and not rx.errors
    for k, pkt in enumerate(pkts):
        assert pkt.is_bundle
        addrs = [m.address for m in pkt.messages]
        assert addrs[0] == "/VMC/Ext/Root/Pos" and addrs[-2:] == ["/VMC/Ext/OK", "/VMC/Ext/T"]
        by = pkt.by_address()
        assert [m.typetags for m in by["/VMC/Ext/Root/Pos"]] == ["sfffffff"]
        bones = by["/VMC/Ext/Bone/Pos"]
        assert [m.args[0] for m in bones] == list(JOINT_NAMES)  # Unity HumanBodyBones names
        assert all(m.typetags == "sfffffff" for m in bones)
        assert by["/VMC/Ext/OK"][0].typetags == "iiii"
        assert by["/VMC/Ext/OK"][0].args == [1, 3, 0, 1]  # loaded, calibrated, normal mode, tracking ok
        assert by["/VMC/Ext/T"][0].typetags == "f"
        assert by["/VMC/Ext/T"][0].args[0] == pytest.approx(k / 60, abs=1e-4)  # relative time
    assert out.stats.frames_sent == 5 and out.stats.frames_dropped_nonfinite == 0


HALF_TURN_Y = [0.0, 1.0, 0.0, 0.0]  # Unity x y z w: 180 degrees about +Y


def test_vmc_tpose_is_identity_local_rotations_and_unity_offsets(rx):
    """Default (bone_positions none): the root carries the translation, the Hips keep their standing
    height; the T-pose facing canonical (OpenVR) +Z faces Unity -Z, so the Hips turn a half turn."""
    out = VMCOutput("127.0.0.1", rx.port, hips_height=0.85)
    out.send(make_frame(root=(0.3, 0.9, -0.4)))
    root, bones = vmc_pose(rx.wait_for(1)[0])
    np.testing.assert_allclose(root, [0.3, 0.05, 0.4, 0, 0, 0, 1], atol=F32)  # (x, y - 0.85, -z): 5 cm tiptoe
    np.testing.assert_allclose(bones["Hips"][:3], [0.0, 0.85, 0.0], atol=F32)
    np.testing.assert_allclose(np.abs(bones["Hips"][3:]), HALF_TURN_Y, atol=F32)
    for j, n in enumerate(JOINT_NAMES):
        if j:
            np.testing.assert_allclose(np.abs(bones[n][3:]), [0, 0, 0, 1], atol=F32)
            np.testing.assert_allclose(bones[n][:3], REFERENCE_OFFSETS[j] * [-1, 1, 1], atol=F32)
    # the avatar's left upper arm offset points to the Unity humanoid's left, -X (in the Hips' frame)
    assert bones["LeftUpperArm"][0] < 0 < bones["RightUpperArm"][0]


def test_vmc_left_hand_raised_arrives_raised_on_the_left(rx):
    frame = left_arm_raised_frame()
    VMCOutput("127.0.0.1", rx.port).send(frame)
    root, bones = vmc_pose(rx.wait_for(1)[0])
    wp, wm = unity_fk(root, bones)
    lh, rh, head = wp["LeftHand"], wp["RightHand"], wp["Head"]
    left_u = wm["Hips"] @ np.array([-1.0, 0.0, 0.0])  # a Unity humanoid's left
    np.testing.assert_allclose(left_u, [1.0, 0.0, 0.0], atol=1e-6)  # facing Unity -Z, its left is +X
    assert np.dot(lh - wp["Hips"], left_u) > 0.05 and lh[1] > head[1] + 0.3  # on its left, above the head
    assert np.dot(rh - wp["Hips"], left_u) < -0.3 and abs(rh[1] - wp["RightShoulder"][1]) < 0.01
    # the whole body rebuilt in Unity is the canonical body in SteamVR's frame
    for j, n in enumerate(JOINT_NAMES):
        np.testing.assert_allclose(wp[n], to_unity_position(frame.world_positions[j]), atol=1e-5)
        np.testing.assert_allclose(wm[n], S @ quat.to_matrix(frame.world_rotations[j]) @ M, atol=1e-5)


def test_vmc_avatar_facing_steamvr_forward_has_its_left_on_minus_x(rx):
    """A user facing SteamVR's forward (OpenVR -Z) drives an avatar facing Unity +Z, left on -X."""
    local = quat.identity((len(JOINT_NAMES),))
    local[0] = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.pi)
    local[JOINT_INDEX["LeftUpperArm"]] = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    VMCOutput("127.0.0.1", rx.port).send(make_frame(local))
    root, bones = vmc_pose(rx.wait_for(1)[0])
    wp, wm = unity_fk(root, bones)
    np.testing.assert_allclose(wm["Hips"] @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-6)
    assert wp["LeftHand"][0] < wp["Hips"][0] - 0.1 < wp["RightHand"][0] - 0.2
    np.testing.assert_allclose(np.abs(bones["Hips"][3:]), [0, 0, 0, 1], atol=F32)


def test_vmc_hips_and_origin_modes(rx):
    frame = make_frame(root=(0.3, 0.9, -0.4))
    VMCOutput("127.0.0.1", rx.port, bone_positions="hips").send(frame)
    VMCOutput("127.0.0.1", rx.port, bone_positions="hips", root="origin").send(frame)
    (floor_root, floor_bones), (origin_root, origin_bones) = (vmc_pose(p) for p in rx.wait_for(2))
    np.testing.assert_allclose(floor_root, [0.3, 0.0, 0.4, 0, 0, 0, 1], atol=F32)  # the floor under the hips
    np.testing.assert_allclose(floor_bones["Hips"][:3], [0.0, 0.9, 0.0], atol=F32)
    np.testing.assert_allclose(origin_root, [0, 0, 0, 0, 0, 0, 1], atol=F32)
    np.testing.assert_allclose(origin_bones["Hips"][:3], [0.3, 0.9, 0.4], atol=F32)
    with pytest.raises(ValueError, match="bone_positions"):
        VMCOutput("127.0.0.1", rx.port, root="origin")  # with 'none' the root carries the translation
    with pytest.raises(ValueError, match="bone_positions must be one of none, hips, all"):
        VMCOutput("127.0.0.1", rx.port, bone_positions="some")


def _crouch(depth: float):
    """A frame whose hips are ``depth`` below standing (the knees bent is the engine's business)."""
    standing = standing_hips_height(REFERENCE_OFFSETS)
    return make_frame(root=(0.2, standing - depth, 0.5)), standing


@pytest.mark.parametrize("applies_positions", [True, False])
def test_vmc_default_crouch_lowers_the_hips_whether_or_not_positions_are_applied(rx, applies_positions):
    """EVMC4U's BonePositionSynchronize on (every received position applied) or off (the model keeps
    its own offsets, here a model 20 % taller): with the default, a 30 cm crouch lowers the hips 30 cm
    in both, and standing puts the hips at the model's own hip height."""
    out = VMCOutput("127.0.0.1", rx.port)
    tall = REFERENCE_OFFSETS * 1.2
    heights = []
    for depth in (0.0, 0.3):
        frame, standing = _crouch(depth)
        out.send(frame)
        root, bones = vmc_pose(rx.wait_for(len(heights) + 1)[-1])
        if not applies_positions:  # rotations only; the model's own (taller) offsets and hip height
            own_hips = np.array([0.0, standing * 1.2, 0.0])
            bones = {n: ([*(own_hips if j == 0 else tall[j] * [-1, 1, 1])] + list(b[3:]))
                     for j, (n, b) in enumerate((n, bones[n]) for n in JOINT_NAMES)}
        wp, _ = unity_fk(root, bones)
        heights.append(wp["Hips"][1])
    rest = standing * (1.2 if not applies_positions else 1.0)
    assert heights[0] == pytest.approx(rest, abs=1e-5)
    assert heights[0] - heights[1] == pytest.approx(0.3, abs=1e-5)


def test_vmc_hips_mode_loses_the_crouch_where_positions_are_not_applied(rx):
    """Why 'none' is the default: with 'hips' the crouch lives in the Hips' position only."""
    out = VMCOutput("127.0.0.1", rx.port, bone_positions="hips")
    roots = []
    for k, depth in enumerate((0.0, 0.3)):
        out.send(_crouch(depth)[0])
        roots.append(vmc_pose(rx.wait_for(k + 1)[-1])[0])
    assert roots[0][1] == roots[1][1] == 0.0  # the root stays on the floor: a rotations-only model does not crouch


def test_vmc_state_reflected_in_ok(rx):
    out = VMCOutput("127.0.0.1", rx.port)
    out.set_state(tracking=False)
    out.send(make_frame())
    out.set_state(tracking=True, calibration_state="calibrating")
    out.send(make_frame())
    a, b = rx.wait_for(2)
    assert a.by_address()["/VMC/Ext/OK"][0].args == [1, 3, 0, 0]
    assert b.by_address()["/VMC/Ext/OK"][0].args == [1, 2, 0, 1]
    with pytest.raises(ValueError):
        VMCOutput("127.0.0.1", rx.port, calibration_state="bogus")


def test_vmc_real_mocap_raise_left_hand_round_trip(rx, bundled_data_dir):
    m = load_canonical(bundled_data_dir / "dataset-2/dataset-2_raise-up-left-hand_normal_019.bvh.gz")
    pos, rot = m.world()
    i = int(np.argmax(pos[:, JOINT_INDEX["LeftHand"], 1]))
    frame = BodyFrame(t=i / m.fps, local_rotations=m.rotations[i], root_position=m.root_positions[i],
                      offsets=m.offsets, world_positions=pos[i], world_rotations=rot[i])
    VMCOutput("127.0.0.1", rx.port).send(frame)
    root, bones = vmc_pose(rx.wait_for(1)[0])
    wp, wm = unity_fk(root, bones)
    for j, n in enumerate(JOINT_NAMES):
        np.testing.assert_allclose(wp[n], to_unity_position(pos[i, j]), atol=1e-4)
        np.testing.assert_allclose(wm[n], S @ quat.to_matrix(rot[i, j]) @ M, atol=1e-4)
        np.testing.assert_allclose(unity_matrix(bones[n][3:]) if j == 0 else wm[n], wm[n], atol=1e-6)
    # raised and on the avatar's left, whatever way the actor faces: Unity left = hips * (-1, 0, 0)
    left_u = wm["Hips"] @ np.array([-1.0, 0.0, 0.0])
    assert np.dot(wp["LeftHand"] - wp["Hips"], left_u) > 0.1
    assert wp["LeftHand"][1] > wp["Head"][1]


def test_vmc_refused_options_leave_no_socket_open():
    """A refused calibration state or mode is found before the UDP socket opens (no socket leaks)."""
    from output_frames import resource_warnings_of

    assert not resource_warnings_of(lambda **kw: VMCOutput("127.0.0.1", 9, **kw),
                                    [{"calibration_state": "bogus"}, {"calibration_mode": "bogus"}])
