"""The VRChat OSC trackers output on the wire (real localhost UDP, decoded by python-osc)."""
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
    rot_x,
    rot_y,
    rot_z,
)

from tracker_daemon.kinematics import quat  # noqa: E402
from tracker_daemon.kinematics.skeleton import JOINT_INDEX  # noqa: E402
from tracker_daemon.outputs import make_output  # noqa: E402
from tracker_daemon.outputs.unity import to_unity_position  # noqa: E402
from tracker_daemon.outputs.vrchat import DEFAULT_TRACKERS, TRACKER_JOINTS, VRChatOutput  # noqa: E402


@pytest.fixture
def rx():
    c = OSCCollector()
    yield c
    c.close()


def test_vrchat_all_trackers_addresses_types_and_values(rx):
    frame = left_arm_raised_frame()
    frame.head_position = frame.world_positions[JOINT_INDEX["Head"]] + np.array([0.0, 0.0, 0.01])
    frame.head_rotation = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), 0.3)
    out = make_output("vrchat", "127.0.0.1", rx.port, trackers="all")
    assert isinstance(out, VRChatOutput)
    out.send(frame)
    (pkt,) = rx.wait_for(1)
    assert pkt.is_bundle and not rx.errors
    expected = [a for s in range(1, 9) for a in (f"/tracking/trackers/{s}/position", f"/tracking/trackers/{s}/rotation")]
    expected += ["/tracking/trackers/head/position", "/tracking/trackers/head/rotation"]
    assert [m.address for m in pkt.messages] == expected
    assert all(m.typetags == "fff" for m in pkt.messages)
    by = {m.address: np.array(m.args) for m in pkt.messages}
    for slot, (tracker, (pj, rj)) in enumerate(TRACKER_JOINTS.items(), start=1):
        np.testing.assert_allclose(by[f"/tracking/trackers/{slot}/position"],
                                   to_unity_position(frame.world_positions[JOINT_INDEX[pj]]), atol=F32)
        e = by[f"/tracking/trackers/{slot}/rotation"]
        x, y, z = np.radians(e)
        np.testing.assert_allclose(rot_y(y) @ rot_x(x) @ rot_z(z),
                                   S @ quat.to_matrix(frame.world_rotations[JOINT_INDEX[rj]]) @ M, atol=1e-5)
    # left elbow (slot 7) of the raised arm: facing canonical +Z = Unity -Z, the avatar's left is Unity +X
    elbow = by["/tracking/trackers/7/position"]
    assert elbow[0] > 0 and elbow[1] > frame.world_positions[JOINT_INDEX["LeftShoulder"], 1] + 0.2
    # head from the HMD-derived head, yaw 0.3 rad about canonical +Y: facing Unity -Z turned the other way,
    # Unity yaw 180 deg - 0.3 rad (Unity's yaw is clockwise seen from above, OpenVR's counter-clockwise)
    np.testing.assert_allclose(by["/tracking/trackers/head/position"], to_unity_position(frame.head_position), atol=F32)
    np.testing.assert_allclose(by["/tracking/trackers/head/rotation"], [0.0, 180.0 - np.degrees(0.3), 0.0], atol=1e-3)


def test_vrchat_subset_maps_to_slots_in_given_order(rx):
    out = make_output("vrchat", "127.0.0.1", rx.port, trackers="left_foot, hip", send_head=False)
    assert out.slots == {"left_foot": 1, "hip": 2}
    frame = make_frame()
    for k in range(3):
        out.send(frame)
    pkts = rx.wait_for(3)
    assert len(rx.settle()) == 3
    for pkt in pkts:
        assert pkt.is_bundle
        assert [m.address for m in pkt.messages] == [
            "/tracking/trackers/1/position", "/tracking/trackers/1/rotation",
            "/tracking/trackers/2/position", "/tracking/trackers/2/rotation"]
        by = {m.address: m.args for m in pkt.messages}
        np.testing.assert_allclose(by["/tracking/trackers/1/position"],
                                   to_unity_position(frame.world_positions[JOINT_INDEX["LeftFoot"]]), atol=F32)
        np.testing.assert_allclose(by["/tracking/trackers/2/position"],
                                   to_unity_position(frame.world_positions[JOINT_INDEX["Hips"]]), atol=F32)
        assert all(isinstance(a, float) for m in pkt.messages for a in m.args)


def test_vrchat_head_falls_back_to_head_joint(rx):
    frame = make_frame()
    VRChatOutput("127.0.0.1", rx.port, trackers=["hip"]).send(frame)
    by = rx.wait_for(1)[0].by_address()
    np.testing.assert_allclose(by["/tracking/trackers/head/position"][0].args,
                               to_unity_position(frame.world_positions[JOINT_INDEX["Head"]]), atol=F32)
    np.testing.assert_allclose(by["/tracking/trackers/head/rotation"][0].args, [0, 180, 0], atol=1e-4)


def test_vrchat_head_looking_along_steamvr_forward_is_neutral(rx):
    """VRChat: head Euler (0, 0, 0) is "a neutral forward-looking direction". A level head looking
    along SteamVR's forward (OpenVR -Z, Unity +Z) sends exactly that."""
    frame = make_frame(head=True)
    frame.head_rotation = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.pi)  # canonical +Z -> -Z
    VRChatOutput("127.0.0.1", rx.port, trackers=["hip"]).send(frame)
    e = np.array(rx.wait_for(1)[0].by_address()["/tracking/trackers/head/rotation"][0].args)
    assert np.all(np.minimum(e, 360.0 - e) < 1e-3), e


def test_vrchat_default_trackers_leave_hip_and_feet_to_steamvr(rx):
    """The daemon's user wears VIVE Trackers on the hips and feet, which VRChat reads from SteamVR: by
    default only what those lack goes over OSC (chest, knees), plus the head for alignment."""
    assert DEFAULT_TRACKERS == ("chest", "left_knee", "right_knee")
    out = make_output("vrchat", "127.0.0.1", rx.port)
    assert out.trackers == DEFAULT_TRACKERS and out.send_head
    out.send(make_frame())
    pkt = rx.wait_for(1)[0]
    assert [m.address for m in pkt.messages] == [
        "/tracking/trackers/1/position", "/tracking/trackers/1/rotation",
        "/tracking/trackers/2/position", "/tracking/trackers/2/rotation",
        "/tracking/trackers/3/position", "/tracking/trackers/3/rotation",
        "/tracking/trackers/head/position", "/tracking/trackers/head/rotation"]
    assert VRChatOutput("127.0.0.1", rx.port, trackers="all").trackers == tuple(TRACKER_JOINTS)


@pytest.mark.parametrize("bad", ["left_hand", "hip,hip", ["hip"] * 9])
def test_vrchat_bad_tracker_config(bad):
    with pytest.raises(ValueError, match="trackers"):
        VRChatOutput("127.0.0.1", 9, trackers=bad)


def test_vrchat_refused_options_leave_no_socket_open():
    """A refused option is found before the UDP socket opens: nothing left for the garbage collector to
    warn about (a caller that retries with corrected options must not leak one socket a try)."""
    from output_frames import resource_warnings_of

    assert not resource_warnings_of(lambda **kw: VRChatOutput("127.0.0.1", 9, **kw), [{"trackers": "nose"}, {"send_head": "false"}])
