"""Frames and Unity-side reference math for the output tests (test_outputs*.py,
test_osc_encoding.py).

The Unity math here is written out independently of ``tracker_daemon.outputs.unity``
(Unity's documented formulas), so the tests check the conversion rather than
repeat it: ``unity_matrix`` is Unity's ``Matrix4x4.Rotate``, ``unity_fk`` is what a
VMC Marionette does with the bones it receives.
"""
from __future__ import annotations

import socket

import numpy as np

from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.fk import forward_kinematics
from tracker_daemon.kinematics.skeleton import (
    JOINT_INDEX,
    JOINT_NAMES,
    PARENTS,
    REFERENCE_OFFSETS,
)
from tracker_daemon.outputs.base import BodyFrame

M = np.diag([-1.0, 1.0, 1.0])  # the canonical body's left (+X) -> a Unity humanoid's left (-X)
S = np.diag([1.0, 1.0, -1.0])  # OpenVR's world -> Unity's, as SteamVR's plugin does (below)
F32 = 1e-5  # float32 round trip tolerance for values ~1


def make_frame(local: np.ndarray | None = None, root=(0.1, 0.95, 0.2), t: float = 1000.0,
               offsets: np.ndarray = REFERENCE_OFFSETS, head=False) -> BodyFrame:
    local = quat.identity((len(JOINT_NAMES),)) if local is None else np.asarray(local, dtype=float)
    root = np.asarray(root, dtype=float)
    pos, rot = forward_kinematics(local, root, offsets, PARENTS)
    f = BodyFrame(t=t, local_rotations=local, root_position=root, offsets=np.array(offsets),
                  world_positions=pos, world_rotations=rot)
    if head:
        f.head_position = pos[JOINT_INDEX["Head"]] + np.array([0.0, 0.0, 0.01])
        f.head_rotation = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), 0.3)
    return f


def left_arm_raised_frame() -> BodyFrame:
    """Left arm (canonical +X side) rotated straight up: +X -> +Y about +Z."""
    local = quat.identity((len(JOINT_NAMES),))
    local[JOINT_INDEX["LeftUpperArm"]] = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    return make_frame(local)


def random_quats(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def unity_matrix(q_u):
    """Unity's Quaternion -> Matrix4x4.Rotate (x y z w), written out independently."""
    x, y, z, w = q_u
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def steamvr_rigid_transform(m34):
    """SteamVR's Unity plugin, ``SteamVR_Utils.RigidTransform(HmdMatrix34_t pose)``, written out:
    it copies the 3x4 pose into a Unity Matrix4x4 negating m[0,2], m[1,2], m[2,0], m[2,1] and
    m[2,3]; returns (position, 3x3 rotation) in Unity's axes."""
    m = np.array(m34, dtype=float)
    u = m.copy()
    u[0, 2], u[1, 2], u[2, 0], u[2, 1], u[2, 3] = -m[0, 2], -m[1, 2], -m[2, 0], -m[2, 1], -m[2, 3]
    return u[:, 3], u[:, :3]


def unity_matrix_batch(qs):
    return np.stack([unity_matrix(q) for q in qs])


def unity_fk(root_pq, bones):
    """What a Marionette does: root transform, then each bone's local pose, in Unity."""
    root_p = np.array(root_pq[:3])
    root_m = unity_matrix(root_pq[3:])
    world_p, world_m = {}, {}
    for j, name in enumerate(JOINT_NAMES):
        lp = np.array(bones[name][:3])
        lm = unity_matrix(bones[name][3:])
        pm, pp = (root_m, root_p) if PARENTS[j] < 0 else (world_m[JOINT_NAMES[PARENTS[j]]], world_p[JOINT_NAMES[PARENTS[j]]])
        world_p[name] = pp + pm @ lp
        world_m[name] = pm @ lm
    return world_p, world_m


def vmc_pose(pkt):
    """(root args after "root", {bone name: 7 floats}) of one received VMC bundle."""
    by = pkt.by_address()
    root = by["/VMC/Ext/Root/Pos"][0].args
    assert root[0] == "root"
    bones = {m.args[0]: m.args[1:] for m in by["/VMC/Ext/Bone/Pos"]}
    return root[1:], bones


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def resource_warnings_of(make, refused: list[dict]) -> list:
    """The ResourceWarnings left after ``make(**kw)`` raised ValueError for each ``kw`` (a socket opened
    before the option was refused shows here once collected)."""
    import gc
    import warnings

    import pytest

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResourceWarning)
        for kw in refused:
            with pytest.raises(ValueError):
                make(**kw)
        gc.collect()
    return [w for w in caught if issubclass(w.category, ResourceWarning)]
