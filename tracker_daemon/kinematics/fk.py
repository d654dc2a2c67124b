"""Forward kinematics in numpy: local rotations and offsets to world transforms."""
from __future__ import annotations

import numpy as np

from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import PARENTS


def forward_kinematics(
    local_rot: np.ndarray,
    root_pos: np.ndarray,
    offsets: np.ndarray,
    parents: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """World joint positions (..., J, 3) and rotations (..., J, 4).

    ``local_rot`` (..., J, 4); ``root_pos`` (..., 3); ``offsets`` (J, 3) or
    (..., J, 3), each joint's translation in its parent's frame (the root's
    entry is ignored: the root sits at ``root_pos``). Parents come before
    children.
    """
    J = local_rot.shape[-2]
    offsets = np.broadcast_to(offsets, local_rot.shape[:-1] + (3,))
    g_rot = [None] * J
    g_pos = [None] * J
    for j in range(J):
        p = parents[j]
        if p < 0:
            g_rot[j] = local_rot[..., j, :]
            g_pos[j] = np.asarray(root_pos, dtype=float)
        else:
            g_rot[j] = quat.mul(g_rot[p], local_rot[..., j, :])
            g_pos[j] = g_pos[p] + quat.rotate(g_rot[p], offsets[..., j, :])
    return np.stack(g_pos, axis=-2), np.stack(g_rot, axis=-2)


def local_from_global(global_rot: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Local rotations from world rotations (inverse of the rotation half of FK)."""
    parents = np.asarray(parents)
    child = np.flatnonzero(parents >= 0)
    local = np.array(global_rot, copy=True)
    local[..., child, :] = quat.mul(quat.conj(global_rot[..., parents[child], :]), global_rot[..., child, :])
    return local


_PARENT_LIST = [int(p) for p in PARENTS]  # the canonical skeleton's
# Joint 0 is the root and the only joint without a parent (the loop below starts after it).
assert _PARENT_LIST[0] < 0 and all(0 <= p < j for j, p in enumerate(_PARENT_LIST) if j)
_CHILD_PARENTS = _PARENT_LIST[1:]


def forward_kinematics_frame(local: np.ndarray, root: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics of ONE frame, the per-tick hot path: the same result as
    :func:`forward_kinematics` for the canonical skeleton, in plain Python floats
    (for 21 joints numpy's per-call overhead costs more than the arithmetic)."""
    L = np.asarray(local, dtype=float).tolist()
    O = np.asarray(offsets, dtype=float).tolist()
    rx, ry, rz = np.asarray(root, dtype=float).reshape(3).tolist()
    G: list = [tuple(L[0])]
    P: list = [(rx, ry, rz)]
    g_flat: list = list(L[0])  # the same numbers, flat, for the arrays returned (one copy each)
    p_flat: list = [rx, ry, rz]
    for (bw, bx, by, bz), (vx, vy, vz), p in zip(L[1:], O[1:], _CHILD_PARENTS):
        aw, ax, ay, az = G[p]
        g = (aw * bw - ax * bx - ay * by - az * bz,
             aw * bx + ax * bw + ay * bz - az * by,
             aw * by - ax * bz + ay * bw + az * bx,
             aw * bz + ax * by - ay * bx + az * bw)
        # rotate the offset by the parent's world rotation: v + w t + u x t, t = 2 u x v
        tx = 2.0 * (ay * vz - az * vy)
        ty = 2.0 * (az * vx - ax * vz)
        tz = 2.0 * (ax * vy - ay * vx)
        px, py, pz = P[p]
        q = (px + vx + aw * tx + (ay * tz - az * ty),
             py + vy + aw * ty + (az * tx - ax * tz),
             pz + vz + aw * tz + (ax * ty - ay * tx))
        G.append(g)
        P.append(q)
        g_flat += g
        p_flat += q
    n = len(G)
    return np.array(p_flat).reshape(n, 3), np.array(g_flat).reshape(n, 4)
