"""Canonical <-> Unity coordinate conversion (VMC protocol, VRChat OSC trackers).

Two different things are converted, and they need two different maps:

- **The world** (where the room is): the canonical world is OpenVR's standing space
  (metres, right-handed, Y up). Unity scenes built with SteamVR see it through
  SteamVR's Unity plugin, ``SteamVR_Utils.RigidTransform(HmdMatrix34_t)``, which
  negates the third row and column of the pose: ``S = diag(1, 1, -1)``,
  ``p_u = S p = (x, y, -z)``, ``R_u = S R S``. Every output uses this map for world
  positions, so the avatar stands where the user stands in SteamVR (SteamVR's own
  camera rig, and VRChat, which runs on SteamVR, see the same room).
- **The avatar's body** (which way is its left): the canonical avatar's T-pose faces
  +Z with +X on its LEFT; a Unity humanoid's T-pose faces +Z with its left on -X. The
  two body frames differ by the mirror ``M = diag(-1, 1, 1)``: a bone offset ``v``
  (in its parent's T-pose-aligned frame) is ``M v`` in Unity, and a LOCAL rotation
  (relative to the parent, T-pose = identity) is ``M L M``.

A bone's WORLD rotation maps from the avatar's body frame into the world, so it takes
one of each: ``R_u = S R M``. In the T-pose facing canonical +Z (OpenVR +Z, which is
Unity -Z) that is ``S M = Ry(180 deg)``: the Unity avatar faces -Z, as the user does.
The composition stays consistent: the world rotation of a child is
``S W_p M . M L M = S (W_p L) M``.

Quaternions, canonical (w, x, y, z) -> Unity's own x y z w order:

=====================  ============  ===================================
what                   matrix        Unity quaternion (x y z w)
=====================  ============  ===================================
local (body) rotation  M R M         (x, -y, -z, w)
world bone rotation    S R M         (-z, w, -x, y)
device (SteamVR) pose  S R S         (-x, -y, z, w)
=====================  ============  ===================================

(a mirror flips a rotation's axis as an axial vector, ``a -> det(D) D a``, keeping the
angle, which gives the first and the last; the world one is ``Ry(180) . M R M``.)

Unity's quaternion algebra is the usual Hamilton one, only stored x y z w: a Unity
quaternion put back in w x y z order works with ``tracker_daemon.kinematics.quat``
in Unity's axes (``quat.to_matrix`` is Unity's ``Matrix4x4.Rotate``, ``quat.mul``
its ``a * b``).

Unity's Euler angles (``Transform.eulerAngles``, ``Quaternion.Euler``) rotate
"z degrees around the z axis, x degrees around the x axis, and y degrees around
the y axis; applied in that order", i.e. ``R = Ry(y) @ Rx(x) @ Rz(z)`` acting on
column vectors: ``quat.to_euler(q, "yxz")`` with the angles reordered to (x, y, z),
plus Unity's rules for the range ([0, 360)) and for gimbal lock.
"""
from __future__ import annotations

import math

import numpy as np

from tracker_daemon.kinematics import quat

_WORLD = np.array([1.0, 1.0, -1.0])  # S: SteamVR_Utils.RigidTransform
_BODY = np.array([-1.0, 1.0, 1.0])  # M: the canonical body's left (+X) is Unity's -X
_BODY_QUAT = np.array([1.0, 1.0, -1.0, -1.0])  # (w, x, y, z) -> (w, x, -y, -z): M R M
_DEVICE_QUAT = np.array([1.0, -1.0, -1.0, 1.0])  # (w, x, y, z) -> (w, -x, -y, z): S R S
_WXYZ_TO_XYZW = [1, 2, 3, 0]
_XYZW_TO_WXYZ = [3, 0, 1, 2]
_YXZ_TO_XYZ = [1, 0, 2]  # to_euler(q, "yxz") lists (y, x, z); Unity lists (x, y, z)
_NEAR_LOCK_DEG = 89.9  # Unity's gimbal lock (|x| within ~6e-5 degrees of 90) can only occur beyond this


# ------------------------------------------------------------------ the world (SteamVR's map)

def to_unity_position(p: np.ndarray) -> np.ndarray:
    """World positions (..., 3), OpenVR/canonical -> Unity (SteamVR's): (x, y, -z)."""
    return np.asarray(p, dtype=float) * _WORLD


def from_unity_position(p_u: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_unity_position` (S is its own inverse): SteamVR's way back."""
    return np.asarray(p_u, dtype=float) * _WORLD


def to_unity_world_quat(q: np.ndarray) -> np.ndarray:
    """A bone's canonical WORLD rotation (..., 4) w x y z -> Unity (x y z w): S R M."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([-z, w, -x, y], axis=-1)


def from_unity_world_quat(q_u: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_unity_world_quat`: Unity (x y z w) -> canonical w x y z."""
    q_u = np.asarray(q_u, dtype=float)
    a, b, c, d = q_u[..., 0], q_u[..., 1], q_u[..., 2], q_u[..., 3]
    return np.stack([b, -c, d, -a], axis=-1)


def device_to_unity_quat(q: np.ndarray) -> np.ndarray:
    """A device's OpenVR rotation (w x y z) -> Unity (x y z w), as SteamVR's plugin: S R S."""
    return (np.asarray(q, dtype=float) * _DEVICE_QUAT)[..., _WXYZ_TO_XYZW]


def device_from_unity_quat(q_u: np.ndarray) -> np.ndarray:
    """Inverse of :func:`device_to_unity_quat`."""
    return np.asarray(q_u, dtype=float)[..., _XYZW_TO_WXYZ] * _DEVICE_QUAT


# ------------------------------------------------------------------ the body (the mirror M)

def to_unity_offset(v: np.ndarray) -> np.ndarray:
    """Bone offsets (..., 3) in a T-pose-aligned parent frame -> Unity's: (-x, y, z)."""
    return np.asarray(v, dtype=float) * _BODY


def from_unity_offset(v_u: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_unity_offset` (the mirror is its own inverse)."""
    return np.asarray(v_u, dtype=float) * _BODY


def to_unity_quat(q: np.ndarray) -> np.ndarray:
    """Canonical LOCAL rotations (..., 4) w x y z -> Unity quaternions (..., 4) in
    Unity's x y z w order: M R M = (x, -y, -z, w)."""
    return (np.asarray(q, dtype=float) * _BODY_QUAT)[..., _WXYZ_TO_XYZW]


def from_unity_quat(q_u: np.ndarray) -> np.ndarray:
    """Unity local rotations (..., 4) x y z w -> canonical (..., 4) w x y z."""
    return np.asarray(q_u, dtype=float)[..., _XYZW_TO_WXYZ] * _BODY_QUAT


# ------------------------------------------------------------------ Euler angles

def unity_euler_deg(q_u: np.ndarray) -> np.ndarray:
    """Unity Euler angles (..., 3) in degrees, [0, 360), of Unity quaternions
    (..., 4) x y z w, such that ``R = Ry(y) @ Rx(x) @ Rz(z)``.

    At gimbal lock (x = +-90 degrees, cos x < 1e-6) z is set to 0 and y takes
    the whole yaw, as Unity does.
    """
    q_u = np.asarray(q_u, dtype=float)
    shape = q_u.shape[:-1]
    # Normalised in Unity's order, then reordered: the same bits as ever on the wire.
    q = quat.normalize(q_u.reshape(-1, 4))[:, _XYZW_TO_WXYZ]
    e = quat.to_euler(q, "yxz")[:, _YXZ_TO_XYZ]
    near = np.abs(e[:, 0]) > _NEAR_LOCK_DEG
    if np.any(near):
        # With R = Ry(y) Rx(x) Rz(z): m12 = -sin x; at cos x = 0, (m00, -m20) ~ (cos, sin) of the yaw left.
        m = quat.to_matrix(q[near])
        sin_x = np.clip(-m[:, 1, 2], -1.0, 1.0)
        lock = np.sqrt(np.maximum(1.0 - sin_x * sin_x, 0.0)) < 1e-6
        e_near = e[near]
        e_near[lock, 1] = np.degrees(np.arctan2(-m[lock, 2, 0], m[lock, 0, 0]))
        e_near[lock, 2] = 0.0
        e[near] = e_near
    deg = np.mod(e, 360.0)
    # mod can return exactly 360.0 for tiny negative inputs
    deg = np.where(deg >= 360.0, deg - 360.0, deg)
    return deg.reshape(shape + (3,))


def world_euler_deg(q: np.ndarray) -> np.ndarray:
    """``unity_euler_deg(to_unity_world_quat(q))`` of a few canonical world rotations (..., 4) w x y z
    (VRChat's trackers), the same floats, in :func:`world_euler_rows` 's few steps."""
    q = np.asarray(q, dtype=float)
    rows = world_euler_rows(q.reshape(-1, 4).tolist())
    return np.array(rows, dtype=float).reshape(q.shape[:-1] + (3,))


def world_euler_rows(rows: list) -> list[tuple[float, float, float]]:
    """:func:`world_euler_deg` of rows of plain floats (w, x, y, z), as tuples. The five matrix entries
    the angles need in plain floats, in :func:`unity_euler_deg` 's order of operations; numpy's own
    arcsin and arctan2 (math's may differ in the last bit) over all rows at once; degrees and the
    [0, 360) range as numpy computes them (x * 180/pi; fmod and a sign fix). Near gimbal lock:
    :func:`unity_euler_deg` itself."""
    sin_x, num, den = [], [], []
    for w, x, y, z in rows:
        a, b, c, d = -z, w, -x, y  # S R M in Unity's x y z w, normalised in that order
        n = math.sqrt(a * a + b * b + c * c + d * d)
        if not (n >= 1e-12 or n != n):  # np.maximum(n, 1e-12)
            n = 1e-12
        w, x, y, z = d / n, a / n, b / n, c / n  # back in w x y z (still Unity's axes)
        # quat.to_euler(., "yxz"): x = asin(-m12), y = atan2(m02, m22), z = atan2(m10, m11)
        sin_x.append(min(max(-(2 * (y * z - w * x)), -1.0), 1.0))
        num += (2 * (x * z + w * y), 2 * (x * y + w * z))
        den += (1 - 2 * (x * x + y * y), 1 - 2 * (x * x + z * z))
    k = len(rows)
    if not k:
        return []
    a = np.array(sin_x + num + den)  # (one array for both calls)
    ex = [math.degrees(v) for v in np.arcsin(a[:k]).tolist()]
    if max(map(abs, ex)) > _NEAR_LOCK_DEG:
        e = unity_euler_deg(to_unity_world_quat(np.array(rows, dtype=float)))
        return [tuple(r) for r in e.tolist()]
    yz = np.arctan2(a[k:3 * k], a[3 * k:]).tolist()
    out = []
    for i, ex_i in enumerate(ex):
        e = [v % 360.0 for v in (ex_i, math.degrees(yz[2 * i]), math.degrees(yz[2 * i + 1]))]
        out.append(tuple(v - 360.0 if v >= 360.0 else v for v in e))
    return out


def unity_quat_from_euler_deg(e: np.ndarray) -> np.ndarray:
    """Unity's ``Quaternion.Euler(x, y, z)`` (x y z w): Ry(y) * Rx(x) * Rz(z); the
    inverse of :func:`unity_euler_deg` (what a receiver makes of VRChat's angles)."""
    e = np.asarray(e, dtype=float)
    return quat.from_euler(e[..., _YXZ_TO_XYZ], "yxz")[..., _WXYZ_TO_XYZW]
